"""
Named sets of CRR keywords: the variants of the paper's tables (each preset is the keywords that make that column)
``"paper"``, the paper's whole configuration, and ``"main"``, the recipe of the command line's ``train``.

Used by the benchmark (``benchmarks/paper_tables.py``) and by ``zoo_hyperparams/``; defined only here.
"""

from __future__ import annotations

import copy
from typing import Any

from sb3_crr.policies.base import PAPER_SUPPORT

_BASE: dict[str, dict[str, Any]] = {
    "bc": dict(filter="bc"),
    "crr_exp": dict(filter="exp", advantage="mean"),
    "crr_exp_max": dict(filter="exp", advantage="max"),
    "crr_binary": dict(filter="binary", advantage="mean"),
    "crr_binary_max": dict(filter="binary", advantage="max"),
}

#: The paper's settings where CRR's defaults differ from them or leave them open (appendix A.4.2, A.6, A.7;
#: gradient clipping from DeepMind's reference code): Adam 1e-4, batch 1024, the LayerNorm residual networks,
#: a 5-component mixture with unbounded means and a 1e-4 scale floor, 21 atoms on [0, 100], raw observations,
#: one-step TD with one policy sample in the target, targets copied every 100 steps, and CWP with the component
#: noise off.
PAPER_SETTINGS: dict[str, Any] = dict(
    learning_rate=1e-4,
    batch_size=1024,
    n_action_samples=4,
    n_target_samples=1,
    n_step=1,
    beta=1.0,
    target_update_interval=100,
    tau=1.0,
    max_grad_norm=40.0,
    normalize_observations=False,
    acting_mode="cwp",
    cwp_beta=1.0,
    policy_kwargs=dict(
        net_arch="paper",
        n_components=5,
        min_std=1e-4,
        tanh_means=False,
        n_atoms=21,
        v_min=PAPER_SUPPORT[0],
        v_max=PAPER_SUPPORT[1],
    ),
)

PRESETS: dict[str, dict[str, Any]] = {}
for _name, _kwargs in _BASE.items():
    # The tables' CRR rows act with CWP (section 3.3); "_nocwp" is the ablation of figure 7. BC acts without it.
    PRESETS[_name] = {**_kwargs, "acting_mode": "deterministic" if _name == "bc" else "cwp"}
    if _name != "bc":
        PRESETS[f"{_name}_nocwp"] = {**_kwargs, "acting_mode": "deterministic"}
# Appendix A.3: binary max with the 5-step advantage estimate (an ablation that hurts).
PRESETS["crr_binary_max_kstep5"] = {**_BASE["crr_binary_max"], "k_step": 5, "acting_mode": "cwp"}
# The paper's configuration with binary max, its winner on the easy tasks of table 5.
PRESETS["paper"] = {**_BASE["crr_binary_max"], **PAPER_SETTINGS}
# The main command's recipe: binary max (the paper's winner on the easy tasks of table 5, cartpole swingup among
# them) with 256x256 networks and a batch that trains in a few minutes on 2 CPU cores.
PRESETS["main"] = {
    **_BASE["crr_binary_max"],
    "batch_size": 256,
    "learning_rate": 3e-4,
    "policy_kwargs": dict(net_arch=[256, 256]),
}
#: The main command's budget beside its preset: gradient steps, and evaluation episodes at the end.
MAIN_STEPS, MAIN_EVAL_EPISODES = 20_000, 10


def preset(name: str) -> dict[str, Any]:
    """:return: a copy of the CRR keywords of preset ``name`` (nested dicts copied too)."""
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; presets: {sorted(PRESETS)}")
    return copy.deepcopy(PRESETS[name])
