"""
Pixel encoders: the paper's ResNet torso for camera observations (figure 3), as SB3 features extractors.

Each camera gets its own lower stack, an IMPALA-style ResNet (Espeholt et al. 2018, figure 3: per group a 3x3
convolution, a 3x3 max-pool of stride 2 and residual blocks of two 3x3 convolutions), and with several cameras the
stack is duplicated and the features concatenated with the proprioceptive ones (appendix A.4.2). ``"paper"`` is the
IMPALA size that DeepMind's Acme uses as the default of its ResNet torso (channels 16-32-32, two blocks per group,
a 256-unit output layer); ``"small"`` is a narrower, shallower default that trains on a CPU.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim, is_image_space, is_image_space_channels_first
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

# Sizes of the ResNet stack: channels and residual blocks per group, and the width of its output layer.
RESNET_SIZES: dict[str, dict[str, tuple[int, ...] | int]] = {
    "small": dict(channels=(8, 16, 16), blocks=(1, 1, 1), output_dim=128),
    "paper": dict(channels=(16, 32, 32), blocks=(2, 2, 2), output_dim=256),
}


class ResidualConvBlock(nn.Module):
    """``x + conv(relu(conv(relu(x))))`` with 3x3 convolutions that keep the shape (IMPALA's residual block)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1),
        )

    def forward(self, x: th.Tensor) -> th.Tensor:
        return x + self.net(x)


class ResNetStack(nn.Module):
    """
    The lower stack for one camera: groups of (3x3 conv, 3x3 max-pool of stride 2, residual blocks), then ReLU,
    flatten, and a linear output layer with ReLU.

    :param image_shape: ``(C, H, W)`` of the camera's images (channels first, as SB3 hands them to the networks)
    :param channels: output channels of each group
    :param blocks: residual blocks in each group
    :param output_dim: width of the output layer
    """

    def __init__(self, image_shape: Sequence[int], channels: Sequence[int], blocks: Sequence[int], output_dim: int) -> None:
        super().__init__()
        if len(channels) != len(blocks) or not channels:
            raise ValueError(f"channels {tuple(channels)} and blocks {tuple(blocks)} need one entry per group, and >= 1 group")
        layers: list[nn.Module] = []
        last = image_shape[0]
        for width, n_blocks in zip(channels, blocks):
            layers += [nn.Conv2d(last, width, 3, padding=1), nn.MaxPool2d(3, stride=2, padding=1)]
            layers += [ResidualConvBlock(width) for _ in range(n_blocks)]
            last = width
        self.convolutions = nn.Sequential(*layers, nn.ReLU(), nn.Flatten())
        with th.no_grad():
            flat_dim = self.convolutions(th.zeros(1, *image_shape)).shape[1]
        self.output = nn.Sequential(nn.Linear(flat_dim, output_dim), nn.ReLU())
        self.output_dim = output_dim
        # Channels-last convolutions and max-pools are 1.5-2x faster on CPU (oneDNN) for these widths.
        self.convolutions.to(memory_format=th.channels_last)  # type: ignore[call-overload]

    def forward(self, images: th.Tensor) -> th.Tensor:
        """:param images: ``(B, C, H, W)`` floats in [0, 1]; :return: ``(B, output_dim)``."""
        return self.output(self.convolutions(images.contiguous(memory_format=th.channels_last)))


class PixelEncoder(BaseFeaturesExtractor):
    """
    Features of camera images and proprioception: one :class:`ResNetStack` per image key (the lower stack duplicated
    per camera, appendix A.4.2), concatenated with the flattened non-image keys.

    Takes a Dict observation space (``MultiInputPolicy``) or a single image Box (``CnnPolicy``). Images reach it
    channels first and as floats in [0, 1]: SB3 transposes image observations to CHW and the policy divides them by
    255 on the device (``normalize_images=True``), so a dataset and a buffer keep them as ``uint8``.

    ``policy_kwargs=dict(features_extractor_class=PixelEncoder)`` gives the small encoder;
    ``features_extractor_kwargs=dict(size="paper")`` the paper's.

    :param observation_space: a Dict space with at least one image key, or an image Box
    :param size: ``"small"`` or ``"paper"`` (see ``RESNET_SIZES``)
    :param channels: output channels of each group (overrides the size's)
    :param blocks: residual blocks in each group (overrides the size's)
    :param output_dim: width of each stack's output layer (overrides the size's)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        size: str = "small",
        channels: Sequence[int] | None = None,
        blocks: Sequence[int] | None = None,
        output_dim: int | None = None,
    ) -> None:
        if size not in RESNET_SIZES:
            raise ValueError(f"size: {size!r} is not a ResNet size; choose one of {sorted(RESNET_SIZES)}.")
        preset = RESNET_SIZES[size]
        channels = tuple(channels if channels is not None else preset["channels"])  # type: ignore[arg-type]
        blocks = tuple(blocks if blocks is not None else preset["blocks"])  # type: ignore[arg-type]
        output_dim = int(output_dim if output_dim is not None else preset["output_dim"])  # type: ignore[arg-type]
        subspaces = _subspaces(observation_space)
        cameras = [key for key, space in subspaces.items() if _is_camera(key, space)]
        if not cameras:
            raise ValueError(
                f"observation_space: no image key in {observation_space}; PixelEncoder needs at least one uint8 image "
                "(shape (C, H, W), bounds [0, 255]). Use SB3's CombinedExtractor or FlattenExtractor for vectors."
            )
        others = [key for key in subspaces if key not in cameras]
        proprio_dim = sum(get_flattened_obs_dim(subspaces[key]) for key in others)
        super().__init__(observation_space, features_dim=len(cameras) * output_dim + proprio_dim)
        self.cameras = cameras
        self.proprioception = others
        names = [_module_name(key) for key in cameras]
        if len(set(names)) < len(names):
            raise ValueError(
                f"camera keys {cameras}: two of them name the same module once '.' becomes '_' (torch's module names "
                "cannot hold a '.'); rename one so that each camera gets its own encoder."
            )
        self.stacks = nn.ModuleDict(
            {name: ResNetStack(subspaces[key].shape or (), channels, blocks, output_dim) for name, key in zip(names, cameras)}
        )

    def forward(self, observations: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        """:param observations: a Dict of ``(B, ...)`` tensors, or one ``(B, C, H, W)``; :return: ``(B, features_dim)``."""
        if not isinstance(observations, dict):
            observations = {_SINGLE: observations}
        features = [self.stacks[_module_name(key)](observations[key]) for key in self.cameras]
        features += [observations[key].flatten(start_dim=1) for key in self.proprioception]
        return th.cat(features, dim=1)


_SINGLE = "image"


def _subspaces(observation_space: spaces.Space) -> dict[str, spaces.Space]:
    if isinstance(observation_space, spaces.Dict):
        return dict(observation_space.spaces)
    return {_SINGLE: observation_space}


def _is_camera(key: str, space: spaces.Space) -> bool:
    if not is_image_space(space, check_channels=False):
        return False
    if not is_image_space_channels_first(space):  # type: ignore[arg-type]
        raise ValueError(
            f"observation_space[{key!r}]: image shape {space.shape} is channel-last; the networks take channels-first "
            "images. Build the policy through CRR (which transposes image spaces as SB3's VecTransposeImage does) or "
            "pass VecTransposeImage.transpose_space(space)."
        )
    return True


def _module_name(key: str) -> str:
    """A ``ModuleDict`` key for an observation key (``"walker/egocentric_camera"`` holds a ``/``, which torch allows)."""
    return key.replace(".", "_")
