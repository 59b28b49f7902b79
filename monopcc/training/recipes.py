"""Named training recipes: the paper's, and the authors' released follow-up trainer's.

A recipe is a set of `TrainConfig` settings (loss settings under "loss"), applied over the defaults;
settings given explicitly win over the recipe. `resolve` is what the command line and the ablation use,
and the resolved settings are what a run stores in its config.json.
"""
from __future__ import annotations

import dataclasses

from monopcc.training.config import TrainConfig

RECIPES = {
    # Wang, Zhou et al.: cycle + STM (amplitude of I_t→s, per image) + EMA every 200 steps + L_pcp (at 1e-3,
    # the weight the authors' runs named), per-pixel minimum over sources; follow-up at 5e-5. These are
    # TrainConfig's and LossConfig's defaults.
    "paper": {},
    # the released follow-up trainer (see tests/reference/official_monopcc/README.md)
    "release": {
        "loss": {"stm_amplitude_mix": 0.5, "stm_all_axes": True, "stm_zero_out_of_range": True,
                 "source_reduction": "mean", "pcp_weight": 0.0},
        "lr_followup": 2e-5,
        "ema_refresh": "validation",
    },
}


def recipe_settings(name: str) -> dict:
    """The settings recipe `name` changes: {TrainConfig field: value, "loss": {LossConfig field: value}}."""
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; choose one of {', '.join(RECIPES)}")
    return RECIPES[name]


def resolve(name: str, overrides: dict | None = None, loss_overrides: dict | None = None) -> TrainConfig:
    """TrainConfig of recipe `name`, then `overrides` (TrainConfig fields) and `loss_overrides`
    (LossConfig fields) on top."""
    settings = dict(recipe_settings(name))
    loss = {**settings.pop("loss", {}), **(loss_overrides or {})}
    config = TrainConfig(recipe=name, **{**settings, **(overrides or {})})
    return dataclasses.replace(config, loss=dataclasses.replace(config.loss, **loss))
