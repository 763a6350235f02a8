"""The job parameters are declared once (mvs.params); the API, the CLI, the engine and the docs follow it."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from api_schemas.jobs import JobParams
from mvs import params
from mvs.errors import ConfigError
from mvs.inference import InferenceOptions
from mvs.params import JOB_PARAMS, ReconstructParams, parameters_doc
from mvs.sfm.options import SfmOptions
from worker.engine import to_reconstruct_params
from worker.sfm_stage import sfm_options

DOC = Path(__file__).resolve().parent.parent / "docs" / "parameters.md"


def test_the_api_model_is_made_from_the_one_definition() -> None:
    schema = JobParams.model_json_schema()["properties"]
    assert list(schema) == list(JOB_PARAMS)
    for name, spec in JOB_PARAMS.items():
        field = JobParams.model_fields[name]
        assert field.default == spec.default and field.description == spec.doc, name
    assert schema["num_depth"]["minimum"] == 8 and schema["num_depth"]["maximum"] == 1024  # the service's range
    assert schema["fusion"]["enum"] == list(params.FUSION_MODES)
    assert schema["precision"]["enum"] == list(params.PRECISIONS)


def test_job_defaults_are_the_engine_defaults() -> None:
    engine = ReconstructParams()
    job = to_reconstruct_params(JobParams(), "auto")
    assert job == engine
    shared = params.params_of(InferenceOptions).keys() & params.params_of(ReconstructParams).keys()
    options = InferenceOptions()
    for name in shared - {"confidence"}:  # confidence: the paper's rule by default (docstring)
        assert getattr(options, name) == getattr(engine, name), name
    assert InferenceOptions.of(engine).confidence == engine.confidence == "mass"
    sfm = sfm_options(JobParams(), None)
    for name, field in params.SFM_JOB_PARAMS.items():
        assert getattr(sfm, field) == JOB_PARAMS[name].default == getattr(SfmOptions(), field)


def test_every_job_parameter_reaches_the_engine_or_sfm() -> None:
    engine_fields = {f.name for f in dataclasses.fields(ReconstructParams)}
    for name in JOB_PARAMS:
        assert name in engine_fields or name in params.SFM_JOB_PARAMS, name
    job = JobParams(num_depth=64, max_dim=320, views=[3, 1], num_src=2, fusion="fixed", precision="fp32",
                    confidence="max", confidence_radius=1)
    got = to_reconstruct_params(job, "cpu")
    assert got == ReconstructParams(num_depth=64, max_dim=320, views=(1, 3), num_src=2, fusion="fixed",
                                    precision="fp32", device="cpu", confidence="max", confidence_radius=1)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"num_depth": 1}, "num_depth must be >= 2"), ({"max_dim": 8}, "max_dim must be >= 16"),
     ({"fusion": "magic"}, "fusion must be one of"), ({"confidence_radius": -1}, "confidence_radius must be >= 0"),
     ({"fixed_rel_depth": 0.0}, "fixed_rel_depth must be >= 0.0001"),
     ({"fixed_prob": 1.0}, "fixed_prob must be <= 0.999"),
     ({"fixed_min_views": 0}, "fixed_min_views must be >= 1"),
     ({"fixed_reproj_px": 0.0}, "fixed_reproj_px must be >=")],
)
def test_the_engine_checks_its_ranges(kwargs: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        ReconstructParams(**kwargs)
    if set(kwargs) <= {f.name for f in dataclasses.fields(InferenceOptions)}:
        with pytest.raises(ConfigError, match=message):
            InferenceOptions(**kwargs)


def test_cli_options_follow_the_definition() -> None:
    from nr2_cli.app import build_app

    env = {"COLUMNS": "200", "NO_COLOR": "1"}
    res = CliRunner().invoke(build_app("reconstruct"), ["reconstruct", "--help"], env=env)
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "default: 256" in text and "nr2, d2hc, fixed" in text


def test_parameters_doc_is_generated_from_the_definition() -> None:
    text = parameters_doc()
    if os.environ.get("NR2_UPDATE_DOCS"):
        DOC.write_text(text)
    assert DOC.read_text() == text, "docs/parameters.md is stale: NR2_UPDATE_DOCS=1 pytest tests/test_params.py"


def test_the_definition_and_the_api_model_import_without_torch() -> None:
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('torch', 'numpy', 'open3d'):\n"
        "            raise ImportError(f'blocked: {name}')\n"
        "sys.meta_path.insert(0, Block())\n"
        "import mvs.params, api_schemas.jobs\n"
        "api_schemas.jobs.JobParams(num_depth=64)\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
