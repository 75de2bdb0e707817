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
