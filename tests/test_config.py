"""Config validation: defaults filled, misspelt keys and wrong types point at the key."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from lsfcorpus.cli import main
from lsfcorpus.config import load_config, validate_config
from lsfcorpus.errors import InputError

REPO = Path(__file__).resolve().parents[1]


def test_repo_config_is_valid_and_defaults_are_filled():
    cfg = load_config(REPO / "config.yaml")
    assert cfg["emotions"] == ["joy", "surprise", "anger", "fear", "sadness", "disgust"]
    assert cfg["composite"]["prob_out"] == 0.01
    assert cfg["train"]["n_states"] == 5 and cfg["train"]["n_mix"] == 20
    assert cfg["segment"]["n_states"] == 3
    assert cfg["solve"]["mode"] == "temporal"
    assert cfg["annotation_tier"] == "emotion"


def test_every_schema_leaf_has_type_description_default():
    from lsfcorpus.config import schema

    def leaves(node, path=""):
        for key, sub in node.get("properties", {}).items():
            if sub.get("type") == "object" and "properties" in sub:
                yield from leaves(sub, f"{path}{key}.")
            else:
                yield f"{path}{key}", sub

    found = list(leaves(schema()))
    assert len(found) > 30
    for name, sub in found:
        assert "description" in sub and "default" in sub and ("type" in sub or "enum" in sub), name


def test_misspelt_key_points_at_it(tmp_path):
    bad = {"captures": "x", "solve": {"alpha_bound": 1.0}}
    with pytest.raises(InputError) as err:
        validate_config(bad, tmp_path / "c.yaml")
    msg = str(err.value)
    assert "solve" in msg and "alpha_bound" in msg and "alpha_bounds" in msg


def test_wrong_type_points_at_the_key(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"train": {"n_states": "five"}}))
    with pytest.raises(InputError) as err:
        load_config(path)
    assert "train.n_states" in str(err.value) and str(path) in str(err.value)


def test_check_config_cli_exit_code(tmp_path, capsys):
    path = tmp_path / "c.yaml"
    path.write_text("captres: demo/captures\n")
    assert main(["check-config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "captres" in err and "captures" in err
    path.write_text("captures: demo/captures\n")
    assert main(["check-config", str(path)]) == 2  # no such folder here
    assert "captures: folder demo/captures (in " in capsys.readouterr().err
    for folder in ("demo/captures/alice", "demo/rig"):
        (tmp_path / folder).mkdir(parents=True)
    (tmp_path / "demo/rig/neutral.obj").write_text("v 0 0 0\n")
    (tmp_path / "demo/marker_map.csv").write_text("marker,vertex,role\n")
    assert main(["check-config", str(path), "--directory", str(tmp_path)]) == 0
    assert "prob_out: 0.01" in capsys.readouterr().out


_BOMB = "a0: &a0 [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]\n" for i in range(1, 10))


@pytest.mark.parametrize(("text", "field", "problem"), [
    # ten levels of ten aliases, 10^9 values, referenced from a schema key (issue 30 §2)
    ("notes:\n" + "".join(f"  {ln}\n" for ln in _BOMB.splitlines()) + "emotions: *a9\n",
     None, "its aliases expand to more than 100,000 values"),
    ("seed: 3\nseed: 4\n", None, "key 'seed' given twice (first on line 1)"),
    ("solve:\n  s: .nan\n", "solve.s", "nan is not a finite number"),
    ("composite:\n  prob_out: .nan\n", "composite.prob_out", "nan is not a finite number"),
    ("stabilise:\n  max_gap_s: .nan\n", "stabilise.max_gap_s", "nan is not a finite number"),
    ("solve:\n  alpha_bounds: .inf\n", "solve.alpha_bounds", "inf is not a finite number"),
])
def test_config_yaml_that_would_be_read_wrong_is_refused(tmp_path, text, field, problem):
    """NaN passes every bound of the schema, YAML keeps the last of two equal keys, and an
    alias bomb expands to 10^9 values: each is one error naming the file (and the key)."""
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        load_config(path)
    msg = str(err.value)
    assert str(path) in msg and problem in msg, msg
    if field:
        assert f": {field}: " in msg, msg


def test_a_config_may_share_a_small_value_by_alias(tmp_path):
    """yaml.safe_dump writes an anchor and an alias for a list used twice: still a config."""
    sizes = [3, 5]
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"train": {"model_choice": {"states": sizes,
                                                              "mixtures": sizes}}}))
    assert "&id001" in path.read_text()
    assert load_config(path)["train"]["model_choice"]["mixtures"] == [3, 5]


def test_the_workflow_refuses_a_nan_config_in_one_line(tmp_path):
    """The workflow reads its config through Snakemake and validates it with Snakemake's
    validate: the same checks run there first (before the schema, which NaN passes)."""
    import subprocess
    import sys

    bad = tmp_path / "bad.yaml"
    bad.write_text("solve:\n  s: .nan\n")
    snakemake = Path(sys.executable).with_name("snakemake")
    proc = subprocess.run([snakemake, "-n", "--snakefile", REPO / "Snakefile", "--directory",
                           tmp_path, "--configfile", bad], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 2, proc.stderr
    (line,) = [ln for ln in proc.stderr.splitlines() if "error" in ln.lower()]
    assert line == (f"lsfcorpus check-config: error: {bad}: solve.s: nan is not a finite "
                    "number. Fix: write a finite number (or null where the key allows none)")


@pytest.mark.parametrize(("text", "field", "problem"), [
    ("seed: 3.0\n", "seed", "3.0 is not an integer. Fix: write 3"),
    ("train:\n  n_states: 4.5\n", "train.n_states", "4.5 is not an integer"),
    ("train:\n  model_choice:\n    states: [3, 5.0]\n", "train.model_choice.states.1",
     "5.0 is not an integer"),
    ("seed: 4294967296\n", "seed", "4294967296 is too large"),
    ("emotions: [joy, neutral]\n", "emotions.1", "'neutral' should not be valid"),
    ("annotation_tier: ''\n", "annotation_tier", "should be non-empty"),
])
def test_config_values_the_code_would_misread_are_refused(tmp_path, text, field, problem):
    """Issue 30 §8: JSON Schema counts 3.0 as an integer and takes any size; 'neutral' is
    the label between expressions, not an emotion; an empty tier name matches no tier."""
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        load_config(path)
    msg = str(err.value)
    assert f"{path}: {field}: " in msg and problem in msg, msg
