"""Network bodies: a plain MLP (optionally with Acme's LayerNorm first layer), the paper's residual network (figure 3)
and the recurrent core."""

from __future__ import annotations

import torch as th
from torch import nn

from sb3_crr.settings import check_count

PAPER = "paper"


def activation(activation_fn: type[nn.Module]) -> nn.Module:
    """
    An activation layer of ``activation_fn``; a ReLU works in place. Its input is always a fresh linear output that
    no backward pass reads (a linear's backward needs its input, ReLU's its output), so overwriting it is exact and
    saves one activation-sized allocation per layer and step (and the page faults of touching it anew).
    """
    if issubclass(activation_fn, nn.ReLU):
        return activation_fn(inplace=True)
    return activation_fn()


class ResidualBlock(nn.Module):
    """``LayerNorm(x + MLP[d, d](x))``, a block of the paper's neck."""

    def __init__(self, dim: int, activation_fn: type[nn.Module] = nn.ReLU) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, dim), activation(activation_fn), nn.Linear(dim, dim))
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.norm(x + self.mlp(x))


def torso_layers(input_dim: int, dim: int) -> list[nn.Module]:
    """The paper's torso (figure 3): ``Linear(dim) → LayerNorm → tanh``."""
    return [nn.Linear(input_dim, dim), nn.LayerNorm(dim), nn.Tanh()]


class Torso(nn.Module):
    """
    The paper's torso alone (figure 3). RCRR's critic applies it to the LSTM's output and the action (see
    ``sb3_crr.policies.recurrent``).

    :param input_dim: input features
    :param dim: its width (400 for the critic in the paper)
    """

    def __init__(self, input_dim: int, dim: int = 400) -> None:
        super().__init__()
        self.net = nn.Sequential(*torso_layers(input_dim, dim))
        self.output_dim = dim

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.net(x)


class PaperNetwork(nn.Module):
    """
    The paper's body (figure 3; sizes from DeepMind's reference code; paper section 5):
    torso Linear(torso_dim) → LayerNorm → tanh, then Linear(neck_dim) and ``n_blocks`` residual blocks.

    :param input_dim: input features (observation features, with the action concatenated for the critic)
    :param torso_dim: 300 for the policy, 400 for the critic in the paper
    :param neck_dim: 1024 in the paper
    :param n_blocks: 4 in the paper
    """

    def __init__(self, input_dim: int, torso_dim: int = 300, neck_dim: int = 1024, n_blocks: int = 4) -> None:
        super().__init__()
        self.net = nn.Sequential(
            *torso_layers(input_dim, torso_dim),
            nn.Linear(torso_dim, neck_dim),
            *[ResidualBlock(neck_dim) for _ in range(n_blocks)],
        )
        self.output_dim = neck_dim

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.net(x)


class MlpNetwork(nn.Module):
    """
    Fully connected layers with an activation after each (the output layer is the caller's head).

    With ``layer_norm``, the first layer is followed by LayerNorm and tanh instead of the activation: Acme's
    ``LayerNormMLP`` (acme/jax/networks), the torso of its D4PG networks, which normalises whatever scale the
    observations come in.

    :param input_dim: input features
    :param net_arch: hidden layer sizes
    :param activation_fn: activation class
    :param layer_norm: LayerNorm and tanh after the first layer
    """

    def __init__(
        self, input_dim: int, net_arch: list[int], activation_fn: type[nn.Module] = nn.ReLU, layer_norm: bool = False
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        last = input_dim
        for index, size in enumerate(net_arch):
            layers.append(nn.Linear(last, size))
            layers += [nn.LayerNorm(size), nn.Tanh()] if layer_norm and index == 0 else [activation(activation_fn)]
            last = size
        self.net = nn.Sequential(*layers)
        self.output_dim = last

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.net(x)


def make_body(
    input_dim: int,
    net_arch: list[int] | str,
    activation_fn: type[nn.Module],
    torso_dim: int = 300,
    layer_norm: bool = False,
) -> MlpNetwork | PaperNetwork:
    """
    :param input_dim: input features
    :param net_arch: hidden sizes of an MLP, or ``"paper"`` for :class:`PaperNetwork`
    :param activation_fn: activation of the MLP
    :param torso_dim: first layer of the paper network (300 for the policy, 400 for the critic)
    :param layer_norm: the MLP's first layer is followed by LayerNorm and tanh (see :class:`MlpNetwork`)
    """
    if net_arch == PAPER:
        return PaperNetwork(input_dim, torso_dim=torso_dim)
    if isinstance(net_arch, str):
        raise ValueError(f"net_arch must be a list of layer sizes or {PAPER!r}, got {net_arch!r}")
    return MlpNetwork(input_dim, list(net_arch), activation_fn, layer_norm=layer_norm)


LstmState = tuple[th.Tensor, th.Tensor]


class LstmCore(nn.Module):
    """
    The recurrent core of RCRR: an optional network applied at every step, then ``n_layers`` stacked LSTMs
    (paper section 5: the paper's torso and neck, then 2 x LSTM(1024), before the heads).

    Sequences are time-major, ``(T, B, F)``; a state is ``(h, c)``, each ``(n_layers, B, hidden_size)`` as
    ``torch.nn.LSTM`` (and sb3-contrib's recurrent policies) hold it.

    :param input_dim: features per step
    :param hidden_size: units of each LSTM layer
    :param n_layers: stacked LSTM layers
    :param pre: applied to each step's features before the LSTM (None: the features go in as they are)
    :param lstm_kwargs: further keyword arguments of ``torch.nn.LSTM``
    """

    def __init__(
        self,
        input_dim: int,
        hidden_size: int,
        n_layers: int = 1,
        pre: MlpNetwork | PaperNetwork | None = None,
        lstm_kwargs: dict | None = None,
    ) -> None:
        super().__init__()
        hidden_size, n_layers = check_count("lstm_hidden_size", hidden_size), check_count("n_lstm_layers", n_layers)
        self.pre = pre if pre is not None else nn.Identity()
        lstm_input = pre.output_dim if pre is not None else input_dim
        self.lstm = nn.LSTM(lstm_input, hidden_size, num_layers=n_layers, **(lstm_kwargs or {}))
        self.hidden_size = hidden_size
        self.n_layers = n_layers

    def initial_state(self, batch_size: int, device: th.device | str = "cpu") -> LstmState:
        """:return: the zero state ``(h, c)`` of ``batch_size`` sequences."""
        zeros = th.zeros(self.n_layers, batch_size, self.hidden_size, device=device)
        return zeros, zeros.clone()

    def forward(self, x: th.Tensor, state: LstmState) -> tuple[th.Tensor, LstmState]:
        """
        :param x: ``(T, B, input_dim)``
        :param state: the state before the first step
        :return: the top layer's output ``(T, B, hidden_size)`` and the state after the last step
        """
        return self.lstm(self.pre(x), state)

    @th.no_grad()
    def burn_in(self, x: th.Tensor, valid: th.Tensor, state: LstmState) -> LstmState:
        """
        Advance ``state`` over a prefix without gradient (R2D2's burn-in, Kapturowski et al. 2019), leaving it
        unchanged on the steps where ``valid`` is 0: a prefix left-padded before an episode's start keeps the
        zero state until the episode's first step. A loop over the prefix's steps, with no host-device sync.

        :param x: ``(T_b, B, input_dim)``
        :param valid: ``(T_b, B)``, 1 on the steps that belong to the sequence's episode
        :param state: the state before the prefix
        :return: the state after the prefix
        """
        features = self.pre(x)
        h, c = state
        for step in range(features.shape[0]):
            _, (h_new, c_new) = self.lstm(features[step : step + 1], (h, c))
            keep = valid[step].bool()[None, :, None]
            h, c = th.where(keep, h_new, h), th.where(keep, c_new, c)
        return h, c
