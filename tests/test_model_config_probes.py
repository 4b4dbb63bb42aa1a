"""A hand-edited model config.json fails at load with the file and the field named (issue 14 probes)."""

import json
import shutil

import pytest

from nli_taxonomy.model import InstructionClassifier, ModelLoadError, default_model_dir


@pytest.fixture
def model_copy(tmp_path):
    d = tmp_path / "model"
    shutil.copytree(default_model_dir(), d)
    return d


def _edit(d, **changes):
    cfg = json.loads((d / "config.json").read_text())
    cfg.update(changes)
    (d / "config.json").write_text(json.dumps(cfg))


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"threshold": None}, "threshold"),
        ({"threshold": 1.5}, "threshold"),
        ({"margin": "0.1"}, "margin"),
        ({"pool_layers": []}, "pool_layers"),
        ({"pool_layers": [1, "2"]}, "pool_layers"),
        ({"hidden_sizes": [256, 0]}, "hidden_sizes"),
        ({"ensemble_size": 2.5}, "ensemble_size"),
        ({"normalize": "yes"}, "normalize"),
        ({"training": []}, "training"),
    ],
)
def test_bad_field_types_name_the_file_and_field(model_copy, changes, field):
    _edit(model_copy, **changes)
    with pytest.raises(ModelLoadError) as e:
        InstructionClassifier.from_pretrained(model_copy)
    assert str(model_copy / "config.json") in str(e.value) and field in str(e.value)


def test_pool_layer_beyond_the_encoder_depth_is_refused_at_load(model_copy):
    _edit(model_copy, pool_layers=[99])
    with pytest.raises(ModelLoadError, match=r"pool_layers \[99\] out of range for the 6-layer encoder"):
        InstructionClassifier.from_pretrained(model_copy)
