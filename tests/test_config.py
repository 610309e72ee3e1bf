"""QGDPConfig checks the type and range of every field, with one-line messages."""

import dataclasses
import json

import pytest

from qgdp_jax.config import ConfigError, QGDPConfig

# field -> (values of a wrong type, values out of range, accepted values other than the default)
FIELDS = {
    "variant": (["Q", 1, None, ["q"]], [], ["geq"]),
    "num_quantiles": ([5.0, "11", True], [1, 0, -3], [2, 51, None]),
    "expectile": (["0.7", None, True, float("nan")], [0.0, 1.0, -0.1], [0.9, 0.5]),
    "discount": (["0.99", None, float("inf")], [-0.01, 1.5], [0.0, 1.0, 1]),
    "target_ema": (["x", False], [0.0, 1.01], [1.0, 0.01]),
    "learning_rate": (["fast", None, float("nan")], [0.0, -1e-3], [1e-3, 1]),
    "batch_size": ([64.0, "64", True], [0, -1], [1, 64]),
    "critic_steps": ([10.5, "10", False], [-1], [0, 5]),
    "actor_steps": ([10.5, None], [-1], [0, 5]),
    "steps_per_dispatch": ([1.0, "a"], [0], [1, 7]),
    "scan_unroll": ([2.0, True], [0], [4]),
    "critic_pass": (["fused", 1, None], [], ["split"]),
    "mish_backward": (["remat", True], [], ["recompute"]),
    "hidden_dim": ([32.0, "32"], [0], [8]),
    "num_layers": ([2.5, None], [0], [1, 4]),
    "embed_dim": ([16.0, "16"], [0, -2, 3], [2, 32]),
    "diffusion_steps": ([5.0, "5"], [0], [1, 10]),
    "beta_min": (["0.1", None], [0.0, -1.0, 20.0], [0.5]),
    "beta_max": (["10", None], [0.0, 0.05], [20.0]),
    "label_dropout": (["0.1", True], [-0.1, 1.0], [0.0, 0.5]),
    "label_scale": (["10", float("inf")], [0.0, -1.0], [1.0]),
    "clip_denoised": ([1, 0, "true", None], [], [False]),
    "sample_variance": (["fixed", 1], [], ["posterior"]),
    "max_action": (["1", None], [0.0, -1.0], [2.0]),
}


def test_every_field_has_cases():
    assert set(FIELDS) == {f.name for f in dataclasses.fields(QGDPConfig)}


@pytest.mark.parametrize("name, value", [(n, v) for n, (bad, _, _) in FIELDS.items() for v in bad],
                         ids=lambda x: repr(x)[:16])
def test_a_value_of_the_wrong_type_is_refused_in_one_line(name, value):
    with pytest.raises(ConfigError) as e:
        QGDPConfig(**{name: value})
    msg = str(e.value)
    assert msg.startswith(name) and repr(value) in msg and "\n" not in msg, msg


@pytest.mark.parametrize("name, value", [(n, v) for n, (_, out, _) in FIELDS.items() for v in out],
                         ids=lambda x: repr(x)[:16])
def test_a_value_out_of_range_is_refused_in_one_line(name, value):
    with pytest.raises(ConfigError) as e:
        QGDPConfig(**{name: value})
    msg = str(e.value)
    assert name in msg and "\n" not in msg, msg


@pytest.mark.parametrize("name, value", [(n, v) for n, (_, _, ok) in FIELDS.items() for v in ok],
                         ids=lambda x: repr(x)[:16])
def test_an_accepted_value_is_kept(name, value):
    cfg = QGDPConfig(**{name: value})
    if value is not None:
        assert getattr(cfg, name) == value
    assert QGDPConfig.from_dict(json.loads(cfg.to_json())) == cfg  # and round-trips as JSON


def test_messages_say_what_is_accepted():
    cases = {"variant": ("x", "'q', 'geq'"), "expectile": ("abc", "(0.0, 1.0)"),
             "batch_size": (0, ">= 1"), "clip_denoised": (1, "true or false"),
             "label_dropout": (1.0, "[0.0, 1.0)"), "embed_dim": (3, "even")}
    for name, (value, accepted) in cases.items():
        with pytest.raises(ConfigError, match=None) as e:
            QGDPConfig(**{name: value})
        assert accepted in str(e.value), str(e.value)


def test_num_quantiles_defaults_to_the_papers_n_for_the_variant():
    assert QGDPConfig().num_quantiles == 11 and QGDPConfig(variant="geq").num_quantiles == 101
    assert QGDPConfig(variant="geq", num_quantiles=5).num_quantiles == 5


def test_from_dict_and_replace_validate_too():
    with pytest.raises(ConfigError, match="unknown config keys: \\['widht'\\]"):
        QGDPConfig.from_dict({"widht": 3})
    with pytest.raises(ConfigError, match="mapping"):
        QGDPConfig.from_dict(["variant", "q"])
    with pytest.raises(ConfigError, match="critic_pass"):
        QGDPConfig().replace(critic_pass="fused")
    with pytest.raises(ConfigError, match="beta_min < beta_max"):
        QGDPConfig(beta_min=5.0, beta_max=1.0)
