"""ContractionConfig: one object from a YAML node / dict to every loss, validated once."""
from __future__ import annotations

import pytest
import torch

from torchrl_cdp import ContractionConfig, ContractiveDiffusionActor, DBCLoss, EDPLoss, IDQLLoss, make_qvalue_network
from torchrl_cdp.contraction import PENALTIES, register_penalty
from torchrl_cdp.modules.idql import make_value_network


def test_defaults_and_round_trip():
    cfg = ContractionConfig()
    assert not cfg.enabled and cfg.type == "frobenius_x0" and cfg.time_fraction == 1.0
    full = ContractionConfig(coef=0.5, type="chain", threshold=0.05, num_power_iterations=2, time_fraction=0.3,
                             batch_size=16, estimator="matrix_free", num_probes=2)
    assert ContractionConfig.from_dict(full.to_dict()) == full
    assert ContractionConfig.coerce(full) is full and ContractionConfig.coerce(None) == ContractionConfig()
    assert full.replace(coef=0.0).enabled is False


def test_from_omegaconf_node():
    omegaconf = pytest.importorskip("omegaconf")
    node = omegaconf.OmegaConf.create({"coef": 0.1, "type": "frobenius_x0", "batch_size": None, "time_fraction": 0.1})
    cfg = ContractionConfig.from_dict(node)
    assert cfg == ContractionConfig(coef=0.1, type="frobenius_x0", time_fraction=0.1)
    assert isinstance(cfg.coef, float) and cfg.batch_size is None


@pytest.mark.parametrize("bad, match", [
    ({"gamma": 1.0}, r"unknown contraction setting\(s\) \['gamma'\]"),
    ({"coef": -1}, "contraction coef must be >= 0, got -1.0"),
    ({"coef": float("inf")}, "contraction coef must be >= 0, got inf"),
    ({"coef": "0.1"}, "contraction coef must be a number, got '0.1'"),
    ({"coef": True}, "contraction coef must be a number, got True"),
    ({"type": "spectral"}, r"unknown contraction type 'spectral'; expected one of \[.*'chain'.*'step_map'"),
    ({"threshold": -0.1}, "contraction threshold must be >= 0, got -0.1"),
    ({"type": "chain", "threshold": 1.0}, "needs threshold < 1"),
    ({"num_power_iterations": 1.5}, "num_power_iterations must be an integer, got 1.5"),
    ({"num_power_iterations": 0}, "num_power_iterations must be >= 1"),
    ({"time_fraction": 0}, r"time_fraction must be in \(0, 1\]"),
    ({"batch_size": 0}, "batch_size must be >= 1 or None"),
    ({"estimator": "svd"}, "unknown contraction estimator 'svd'"),
    ({"num_probes": 0}, "num_probes must be >= 1"),
])
def test_bad_settings_are_named(bad, match):
    with pytest.raises(ValueError, match=match):
        ContractionConfig.from_dict(bad)


def test_not_a_mapping():
    with pytest.raises(TypeError, match="contraction settings must be a mapping, got list"):
        ContractionConfig.coerce([("coef", 1.0)])


def test_every_loss_takes_the_one_object():
    actor = ContractiveDiffusionActor(2, 3, num_steps=3)
    cfg = ContractionConfig(coef=0.1, type="frobenius")
    q, v = make_qvalue_network(3, 2, hidden_dim=8), make_value_network(3, hidden_dim=8)
    for loss in (DBCLoss(actor, contraction=cfg), EDPLoss(actor, q, contraction=cfg),
                 IDQLLoss(actor, q, v, contraction=cfg)):
        assert loss.contraction is cfg
    assert DBCLoss(actor, contraction={"coef": 0.1, "type": "frobenius"}).contraction == cfg
    assert not DBCLoss(actor).contraction.enabled
    with pytest.raises(TypeError, match="contraction_coef"):
        DBCLoss(actor, contraction_coef=0.1)  # the old keyword arguments are gone


def test_registry_takes_a_new_penalty():
    @register_penalty("test_zero")
    def zero(p):
        return p.x.new_zeros(p.x.shape[0]), p.x.new_zeros(p.x.shape[0])

    try:
        actor = ContractiveDiffusionActor(2, 3, num_steps=3)
        out = DBCLoss(actor, contraction={"coef": 1.0, "type": "test_zero"})(
            __import__("tensordict").TensorDict({"observation": torch.randn(4, 3), "action": torch.rand(4, 2)}, [4]))
        assert float(out["loss_contraction"]) == 0.0
        with pytest.raises(ValueError, match="already registered"):
            register_penalty("test_zero")(zero)
    finally:
        PENALTIES.pop("test_zero")
