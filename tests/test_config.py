"""Scenario files: the shipped examples load; bad files give errors naming the key and the file."""

import glob
import os

import pytest

from gebc.config import ConfigError, load_scenario

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")
GOOD = open(os.path.join(EXAMPLES, "paper.toml")).read()


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(EXAMPLES, "*.toml"))))
def test_examples_load(path):
    sc = load_scenario(path)
    assert sc.controllers and sc.settings.slices >= 1


def test_three_readings_differ_as_documented():
    printed = load_scenario(os.path.join(EXAMPLES, "paper.toml")).controller("K1")
    reordered = load_scenario(os.path.join(EXAMPLES, "paper-gains-reordered.toml")).controller("K1")
    accel = load_scenario(os.path.join(EXAMPLES, "paper-acceleration.toml")).controller("K1")
    assert printed.parameters["kd"] == [2.0, 2.0, 1.5] and printed.output == "torque"
    assert reordered.parameters["kd"] == [0.025, 0.025, 0.028] and reordered.output == "torque"
    assert accel.parameters["kd"] == [2.0, 2.0, 1.5] and accel.output == "acceleration"


@pytest.mark.parametrize(
    "old, new, key",
    [
        ("lambda2 = 12.0", "lambda2 = 12.0\nlambda3 = 1.0", "barrier.lambda3"),
        ("D = 0.234", "D = 2.5", "barrier.D"),
        ("D = 0.234", 'D = "big"', "barrier.D"),
        ("lambda2 = 12.0", "lambda2 = 5.0", "barrier.lambda2"),  # complex roots
        ("slices = 40", "slices = 0", "algorithm.slices"),
        ("slices = 40", "slices = 4.5", "algorithm.slices"),
        ("delta = 1e-3", "delta = nan", "algorithm.delta"),
        ('name = "direct"', 'name = "fast"', "algorithm.name"),
        ('output = "torque"', 'output = "force"', "controllers[0].output"),
        ('preset = "K1"', 'preset = "K9"', "controller.preset"),
        ('preset = "K1"', 'preset = "K1"\ngain = 3', "controllers[0].gain"),
        ("J = [0.000906, 0.001242, 0.002054]", "J = [0.000906, -0.001242, 0.002054]", "system.J"),
        ('kind = "box", bounds = [0.3, 0.3, 0.3]', 'kind = "box", radius = 0.3', "system.uncertainty.radius"),
        ('kind = "box", bounds = [0.3, 0.3, 0.3]', 'kind = "cone"', "system.uncertainty.kind"),
        ("v_max = 10.0", "v_max = -1.0", "algorithm.v_max"),
        ('cap_mu1 = "larger"', 'cap_mu1 = "huge"', "barrier.cap_mu1"),
    ],
)
def test_bad_scenarios_name_key_and_file(tmp_path, old, new, key):
    assert old in GOOD
    path = tmp_path / "bad.toml"
    path.write_text(GOOD.replace(old, new, 1))
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert err.value.field == key
    assert str(path) in str(err.value)


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_scenario(tmp_path / "nope.toml")
    (tmp_path / "x.toml").write_text("[system\nJ = 1")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_scenario(tmp_path / "x.toml")
