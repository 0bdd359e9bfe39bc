"""The regularized Poisson methods and the data-driven stop through the config and the pipeline's dispatch."""
from __future__ import annotations

import copy

import pytest
import torch

from lfdeconv import LightFieldProjector
from lfdeconv.config import ConfigError, config_from_mapping, demo_mapping, to_mapping
from lfdeconv.config.sections import PenaltyConfig, ReconstructionConfig, StopConfig
from lfdeconv.pipeline.series import ADDED_KEYS, config_hash
from lfdeconv.pipeline.solve import reconstruct
from lfdeconv.reconstruct import RichardsonLucy
from lfdeconv.reconstruct.proximal import PoissonProximalGradient
from lfdeconv.reconstruct.rl_tv import RichardsonLucyTV
from lfdeconv.reconstruct.stopping import HoldoutStop

from tests.conftest import random_psf


def _config(**reconstruction):
    mapping = copy.deepcopy(demo_mapping())
    mapping["reconstruction"].update(reconstruction)
    return config_from_mapping(mapping)


def test_the_new_keys_parse_and_are_checked():
    cfg = _config(method="poisson_pg", penalty={"kind": "hessian", "strength": "auto", "axial_weight": 0.5})
    assert cfg.reconstruction.penalty == PenaltyConfig("hessian", "auto", 1.0, 0.5, [1e-4, 1.0])
    assert _config(stop={"rule": "holdout", "holdout_fraction": 0.2}).reconstruction.stop.rule == "holdout"
    bad = [
        ({"stop": {"rule": "early"}}, "reconstruction.stop.rule"),
        ({"stop": {"rule": "holdout", "holdout_fraction": 1.5}}, "reconstruction.stop.holdout_fraction"),
        ({"stop": {"rule": "holdout", "patience": 0}}, "reconstruction.stop.patience"),
        ({"method": "poisson_pg", "stop": {"rule": "discrepancy"}}, "reconstruction.stop.rule"),
        ({"method": "rl_tv", "penalty": {"strength": "strong"}}, "reconstruction.penalty.strength"),
        ({"method": "rl_tv", "penalty": {"strength": -1.0}}, "reconstruction.penalty.strength"),
        ({"method": "rl_tv", "penalty": {"kind": "hessian"}}, "reconstruction.penalty.kind"),
        ({"method": "rl", "penalty": {"strength": 0.1}}, "reconstruction.penalty"),
        ({"method": "poisson_pg", "penalty": {"bracket": [1.0, 0.1]}}, "reconstruction.penalty.bracket"),
        ({"method": "poisson_pg", "antialias": True}, "reconstruction.antialias"),
    ]
    for update, key in bad:
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            _config(**update)


def test_new_keys_at_their_defaults_leave_the_config_hash_alone():
    mapping = to_mapping(config_from_mapping(demo_mapping()))
    without = copy.deepcopy(mapping)
    for keys in ADDED_KEYS:
        section = without
        for part in keys[:-1]:
            section = section[part]
        section.pop(keys[-1])
    assert config_hash(mapping) == config_hash(without)
    changed = copy.deepcopy(mapping)
    changed["reconstruction"]["stop"]["rule"] = "holdout"
    assert config_hash(changed) != config_hash(mapping)


def _problem(gen):
    H = random_psf((2, 3, 3, 7, 7), gen, torch.float64)
    P = LightFieldProjector(H, background=0.5)
    f = torch.poisson(P(torch.rand((2, 12, 12), generator=gen, dtype=torch.float64)) * 30, generator=gen)
    return P, f


def test_dispatch_runs_what_the_config_names(gen):
    P, f = _problem(gen)
    rc = ReconstructionConfig(method="rl_tv", iterations=8, penalty=PenaltyConfig(strength=0.002, axial_weight=0.5))
    volume, summary = reconstruct(P, f, rc, False, False)
    assert torch.equal(volume, RichardsonLucyTV(P, strength=0.002, axial_weight=0.5, max_iter=8)(f))
    assert summary["strength"] == 0.002 and len(summary["penalty"]["clamped_voxels"]) == 8
    rc = ReconstructionConfig(method="poisson_pg", iterations=6, penalty=PenaltyConfig(kind="hessian", strength=0.05))
    volume, summary = reconstruct(P, f, rc, False, False)
    assert torch.equal(volume, PoissonProximalGradient(P, penalty="hessian", strength=0.05, max_iter=6)(f))
    assert len(summary["objective"]) == 6
    rc = ReconstructionConfig(method="rl", iterations=40, stop=StopConfig(rule="holdout", patience=3))
    volume, summary = reconstruct(P, f, rc, False, False)
    assert torch.equal(volume, RichardsonLucy(P, max_iter=40, stop=HoldoutStop(0.1, 3, 0))(f))
    assert summary["stop_rule"]["rule"] == "holdout"


def test_auto_strength_is_chosen_per_frame(gen):
    P, f = _problem(gen)
    batch = torch.stack([f, torch.poisson(f * 2.0, generator=gen)])
    rc = ReconstructionConfig(method="poisson_pg", iterations=10, penalty=PenaltyConfig(strength="auto"))
    volume, summary = reconstruct(P, batch, rc, False, False)
    assert volume.shape == (2, 2, 12, 12) and len(summary["strength"]) == 2 and len(summary["strength_choice"]) == 2
    for frame, strength, vol in zip(batch, summary["strength"], volume):
        assert torch.equal(vol, PoissonProximalGradient(P, strength=strength, max_iter=10)(frame))
