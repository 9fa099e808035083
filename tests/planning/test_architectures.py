"""The architecture seam: one record per plan-model architecture, asked by eval, bench and
train-denoiser; an option the chosen architecture does not use is refused before any
write; stored configs name their architecture (older ones are read as what they were)."""

from __future__ import annotations

import json
from dataclasses import fields

import pytest
from helpers import connect, run_cli, tiny_denoiser

from difftetris_cli import weights
from difftetris_cli.errors import OptionError
from difftetris_cli.evaluation.config import EvalConfig
from difftetris_cli.planning import architectures as A
from difftetris_cli.planning.checkpoints import CheckpointError


def test_every_record_is_complete_and_names_a_distinct_format():
    formats = [a.checkpoint_format for a in A.ARCHITECTURES.values()]
    assert len(set(formats)) == len(formats) == len(A.ARCHITECTURES) >= 2
    for arch in A.ARCHITECTURES.values():
        assert arch.shipped in weights.DENOISERS
        assert set(arch.reranks) <= set(A.ALL_RERANKS)
        options = arch.options()
        options.validate()  # the defaults are valid
        assert {f.name for f in fields(arch.options)} <= {f.name for f in
                                                           fields(A.ArchitectureOptions)}


@pytest.mark.parametrize("name,expected", [("v1", "maskgit"), ("v2", "causal")])
def test_shipped_checkpoints_are_read_as_their_architecture(name, expected):
    arch = A.of_file(str(weights.DENOISERS[name]))
    assert arch.name == expected and arch.shipped == name
    assert A.architecture(name) is arch is A.architecture(expected)
    model = arch.load(str(weights.DENOISERS[name]))
    assert model.cfg.horizon >= 4


def test_an_unknown_format_is_refused_in_one_line(tmp_path):
    from helpers import foreign_safetensors

    path = foreign_safetensors(tmp_path / "x.safetensors", "denoiser")
    with pytest.raises(CheckpointError) as err:
        A.of_file(str(path))
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("arch,option,value", [
    ("causal", "S", 3),
    ("maskgit", "futures", 2), ("maskgit", "gamma", 0.5), ("maskgit", "tail", "leaf")])
def test_an_option_of_another_architecture_is_refused(arch, option, value):
    cfg = EvalConfig(**{option: value})
    with pytest.raises(OptionError) as err:
        A.check_options(A.architecture(arch), cfg)
    assert err.value.field == option and "not supported" in str(err.value)
    other = next(a for a in A.ARCHITECTURES.values() if a.name != arch)
    A.check_options(other, cfg)  # the architecture that uses it takes it
    A.check_options(A.architecture(arch), EvalConfig())  # defaults pass everywhere


def test_a_rerank_the_architecture_lacks_is_refused():
    with pytest.raises(OptionError, match="mpc on the v1 denoiser"):
        A.check_options(A.architecture("maskgit"), EvalConfig(rerank="mpc"))
    A.check_options(A.architecture("causal"), EvalConfig(rerank="mpc"))


@pytest.mark.parametrize("argv,flag", [
    (["eval", "--S", "3"], "--S 3 on the v2 denoiser"),
    (["eval", "--denoiser", "v1", "--futures", "2"], "--futures 2 on the v1 denoiser"),
    (["eval", "--denoiser", "v1", "--tail", "leaf"], "--tail leaf on the v1 denoiser"),
    (["bench", "--denoiser", "v2", "--S", "3"], "--S 3 on the v2"),
    (["bench", "--denoiser", "v1", "--gamma", "0.5"], "--gamma 0.5 on the v1 denoiser"),
])
def test_the_cli_refuses_an_unused_option_before_any_write(tmp_path, capsys, argv, flag):
    db = tmp_path / "runs.db"
    extra = ["--db", str(db), "--episodes", "1"] if argv[0] == "eval" else ["--decisions", "1"]
    code, out, err = run_cli([*argv, *extra], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and flag in lines[0], err
    assert "not supported" in lines[0]
    assert not db.exists()


def test_a_causal_checkpoint_given_by_path_is_recorded_as_causal(tmp_path, capsys):
    path = tmp_path / "copy_of_v2.safetensors"
    path.write_bytes(weights.DENOISERS["v2"].read_bytes())
    db = tmp_path / "runs.db"
    code, out, err = run_cli(["eval", "--denoiser", str(path), "--K", "4", "--H", "2",
                              "--episodes", "1", "--max-steps", "3", "--db", str(db)], capsys)
    assert code == 0, err
    con = connect(db)
    config = json.loads(con.execute("SELECT config FROM runs").fetchone()[0])
    assert config["arch"] == "causal" and config["denoiser"] == str(path)
    assert A.stored_arch(config) == "causal"


def test_arch_stays_out_of_the_hash():
    with_arch = EvalConfig(arch="causal", denoiser_sha256="ab" * 32)
    without = EvalConfig(denoiser_sha256="ab" * 32)
    assert with_arch.hash_dict() == without.hash_dict()
    assert "arch" in with_arch.to_dict()


def _sha(name: str) -> str:
    return weights.sha256(weights.DENOISERS[name])


@pytest.mark.parametrize("config,expected", [
    ({"planner": "diffusion", "denoiser": "/gone/elsewhere.safetensors",
      "denoiser_sha256": "v2-sha"}, "causal"),
    ({"planner": "diffusion", "denoiser": "/gone/elsewhere.safetensors",
      "denoiser_sha256": "v1-sha"}, "maskgit"),
    ({"planner": "diffusion", "denoiser": "v2", "denoiser_sha256": "0" * 64}, "causal"),
    ({"planner": "diffusion", "denoiser": "/some/path", "denoiser_sha256": "0" * 64},
     "maskgit"),
    ({"planner": "expert", "denoiser": None}, None),
    ({"planner": "diffusion", "arch": "causal", "denoiser": "v1"}, "causal"),
])
def test_older_configs_are_read_as_what_they_were(config, expected):
    config = {k: (_sha(v.split("-")[0]) if isinstance(v, str) and v.endswith("-sha") else v)
              for k, v in config.items()}
    assert A.stored_arch(config) == expected


def test_a_stored_config_without_arch_loads_with_it(tmp_path):
    d = EvalConfig(denoiser="v2", denoiser_sha256=_sha("v2")).to_dict()
    d.pop("arch")
    assert EvalConfig.from_dict(d).arch == "causal"


def test_train_denoiser_takes_architecture_and_shipped_names(tmp_path):
    for name in ("maskgit", "causal", "v1", "v2"):
        assert A.architecture(name).name in ("maskgit", "causal")
    with pytest.raises(OptionError, match="arch"):
        A.architecture("v3")


def test_train_denoiser_refuses_an_unknown_arch_before_any_write(tmp_path, capsys, dataset):
    db = tmp_path / "runs.db"
    code, _, err = run_cli(["train-denoiser", "--arch", "v3", "--data", str(dataset),
                            "--out", str(tmp_path / "o.safetensors"), "--db", str(db)], capsys)
    assert code == 2 and "--arch" in err and not db.exists()


def test_init_of_another_architecture_is_refused_before_any_write(tmp_path, capsys, dataset):
    v1 = tiny_denoiser(tmp_path / "v1.safetensors")
    db = tmp_path / "runs.db"
    code, out, err = run_cli(["train-denoiser", "--arch", "causal", "--init", str(v1),
                              "--data", str(dataset), "--out", str(tmp_path / "o.safetensors"),
                              "--db", str(db)], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "is a maskgit model" in err and "trains a causal model" in err
    assert not db.exists()


@pytest.mark.parametrize("arch", ["maskgit", "causal"])
def test_train_denoiser_runs_each_architecture_through_its_record(tmp_path, capsys, dataset,
                                                                   arch):
    out = tmp_path / f"{arch}.safetensors"
    db = tmp_path / "runs.db"
    code, stdout, err = run_cli(["train-denoiser", "--arch", arch, "--data", str(dataset),
                                 "--out", str(out), "--epochs", "1", "--batch-size", "16",
                                 "--d-model", "16", "--layers", "1", "--heads", "2",
                                 "--ff", "32", "--threads", "1", "--db", str(db)], capsys)
    assert code == 0, err
    assert A.of_file(str(out)).name == arch
    con = connect(db)
    (label,) = con.execute("SELECT label FROM runs WHERE command = 'train-denoiser'").fetchone()
    assert label == f"denoiser-{arch}"
    keys = {k for (k,) in con.execute("SELECT DISTINCT key FROM metrics")}
    assert {"train_loss", "seconds"} <= keys
    sidecar = json.loads(out.with_suffix(".json").read_text())
    assert sidecar["history"] and sidecar["arch"] == arch


def test_every_planner_fits_the_protocol_the_loop_uses():
    from difftetris_cli.evaluation.config import build_planner
    from difftetris_cli.planning.base import Planner

    for cfg in (EvalConfig(denoiser="v1", arch="maskgit", K=4, H=2),
                EvalConfig(denoiser="v2", arch="causal", K=4, H=2),
                EvalConfig(planner="expert"), EvalConfig(planner="dqn", dqn="dqn")):
        planner = build_planner(cfg)
        assert isinstance(planner, Planner)
        planner.prepare()
        assert planner.timer is not None


def test_a_planner_without_the_protocol_is_refused(monkeypatch):
    from dataclasses import replace

    from difftetris_cli.evaluation import config as C
    from difftetris_cli.planning.base import PlanningError

    broken = replace(A.ARCHITECTURES["causal"], build_planner=lambda *a, **k: object())
    monkeypatch.setitem(A.ARCHITECTURES, "causal", broken)
    monkeypatch.setattr(C, "of_checkpoint", lambda meta, path: broken)
    with pytest.raises(PlanningError, match="Planner protocol"):
        C.build_planner(EvalConfig(denoiser="v2", K=4, H=2))
