"""`geact train`'s options are TrainConfig's fields (geact_server/dataclass_cli.py): every field has
its flag, a new field gets one, and a command line parses into the TrainConfig it always did."""

import dataclasses
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

import geact_server.training.loop as loop
from geact_server.dataclass_cli import cli_fields, not_cli, option, parse_argv, to_argv, typer_command, walk
from geact_server.training import TrainConfig
from geact_server.training.cli import register, train


def _app(cls=TrainConfig) -> typer.Typer:
    app = typer.Typer()
    if cls is TrainConfig:
        register(app)
    else:
        typer_command(app, cls, train)

    @app.command()
    def other():  # a second command so typer keeps `train` as a subcommand
        pass

    return app


def _params(cls=TrainConfig) -> dict:
    cmd = typer.main.get_command(_app(cls)).commands["train"]
    return {p.name: p for p in cmd.params}


def _flag(f: dataclasses.Field) -> str:
    return f.metadata.get("flag", "--" + f.name.replace("_", "-"))


def test_every_train_config_field_is_a_flag():
    """Fails when a TrainConfig field has no `geact train` flag, unless it says why (not_cli) or is
    derived (init=False)."""
    params = _params()
    for f in dataclasses.fields(TrainConfig):
        if not f.init:
            continue
        if f.metadata.get("cli", True) is False:
            assert f.metadata.get("why"), f"{f.name}: not_cli without a reason"
            continue
        assert f.name in params, f"TrainConfig.{f.name} has no `geact train` flag"
        p = params[f.name]
        assert f.metadata.get("help"), f"TrainConfig.{f.name} has no help text"
        if f.metadata.get("argument"):
            assert p.param_type_name == "argument"
            continue
        assert _flag(f) in p.opts, (f.name, p.opts)
        if f.type in ("bool", "Optional[bool]"):
            assert "--no-" + f.name.replace("_", "-") in p.secondary_opts


def test_todays_flag_spellings_stay():
    """The flags recipes/run.py (and so the running recipes) pass, and those the docs list."""
    opts = {o for p in _params().values() for o in (*p.opts, *p.secondary_opts)}
    for flag in ("--preset --out --steps --batch --lr --warmup --no-progress --log-every --ckpt-every "
                 "--ckpt-minutes --data --init --latent-cache --resume --variant --adv-weight --colour-weight "
                 "--latent-stats-samples --cooldown --bf16 --seed --zero1 --no-zero1 --embodiment --lpips "
                 "--teacher --init-dcae --dcae-transfer --keep-decoded --progress "
                 "--workers --keep-checkpoints --p-goal").split():
        assert flag in opts, flag
    assert _params()["data"].multiple and _params()["teachers"].multiple


def test_a_new_field_is_a_new_flag():
    @dataclass
    class Wider(TrainConfig):
        new_knob: int = option(7, "a knob added later", min=2)
        tags: list[str] = option(factory=lambda: ["a"], help="repeatable, with a default")
        no_flag: str = not_cli("x", why="set by the program")

    params = _params(Wider)
    assert "--new-knob" in params["new_knob"].opts and params["new_knob"].default == 7
    assert params["tags"].multiple and params["tags"].default == ["a"]
    assert "no_flag" not in params

    @dataclass
    class Untyped(TrainConfig):
        blob: dict = option(None, "a dict typer cannot parse")

    with pytest.raises(TypeError, match="Untyped.blob"):
        cli_fields(Untyped)

    @dataclass
    class NoFlagDefault(TrainConfig):
        pairs: dict = option(factory=dict, help="k=v,...", cli_type=str, parse=dict)

    with pytest.raises(TypeError, match="cli_default"):
        cli_fields(NoFlagDefault)
    with pytest.raises(TypeError, match="why"):
        not_cli(1, why="")
    with pytest.raises(TypeError, match="unknown keys"):
        option(1, "x", minimum=0)


@pytest.fixture
def parsed(monkeypatch):
    """Run `geact train ...` up to the TrainConfig it builds (nothing trains)."""
    got = []

    def fake_train(cfg):
        got.append(cfg)
        return Path(cfg.out) / "checkpoints" / "step-0000001"

    monkeypatch.setattr(loop, "train", fake_train)

    def run(*argv):
        r = CliRunner().invoke(_app(), ["train", *argv], env={"COLUMNS": "250"})
        return r, (got.pop() if got else None)

    return run


def test_recipe_command_line_parses_to_the_same_config(parsed):
    """The command line recipes/run.py builds, as the hand-written options turned it into a TrainConfig."""
    r, cfg = parsed("cotrain", "--preset", "debug", "--out", "/o", "--steps", "300", "--batch", "4", "--lr",
                    "0.0005", "--warmup", "20", "--no-progress", "--log-every", "10", "--ckpt-every", "100000",
                    "--ckpt-minutes", "4", "--adv-weight", "0", "--colour-weight", "0.5",
                    "--latent-stats-samples", "8", "--data", "/d1", "--data", "/d2", "--init", "/pretrained",
                    "--latent-cache", "/cache", "--variant", "e2e-pt", "--resume")
    assert r.exit_code == 0, r.output
    assert "checkpoint: /o/checkpoints/step-0000001" in r.output
    want = TrainConfig(phase="cotrain", data=["/d1", "/d2"], out="/o", preset="debug", init="/pretrained",
                       steps=300, batch=4, lr=0.0005, warmup=20, cooldown=None, bf16=False, seed=0,
                       variant="e2e-pt", init_dcae=None, dcae_transfer="random", log_every=10, ckpt_every=100000,
                       ckpt_minutes=4.0, adv_weight=0.0, colour_weight=0.5, latent_stats_samples=8, resume=True,
                       zero1=None, embodiment=None, latent_cache="/cache", lpips=None, teachers={}, workers=0,
                       keep_decoded=0, progress=False)
    assert asdict(cfg) == asdict(want)
    assert type(cfg.data) is list and type(cfg.teachers) is dict


def test_every_flag_reaches_its_field(parsed):
    r, cfg = parsed("coae", "--data", "/d", "--out", "/o", "--steps", "50", "--cooldown", "0.2", "--bf16",
                    "--seed", "3", "--zero1", "--embodiment", "aloha", "--lpips", "/lp", "--teacher", "siglip2=vlm",
                    "--teacher", "dino=/m/dino", "--init-dcae", "/dcae", "--dcae-transfer", "copy", "--p-goal", "0.1",
                    "--workers", "2", "--keep-decoded", "3", "--keep-checkpoints", "5", "--progress")
    assert r.exit_code == 0, r.output
    want = TrainConfig(phase="coae", data=["/d"], out="/o", steps=50, cooldown=0.2, bf16=True, seed=3, zero1=True,
                       embodiment="aloha", lpips="/lp", teachers={"siglip2": "vlm", "dino": "/m/dino"},
                       init_dcae="/dcae", dcae_transfer="copy", p_goal=0.1, workers=2, keep_decoded=3,
                       keep_checkpoints=5, progress=True)
    assert asdict(cfg) == asdict(want)
    r, cfg = parsed("idm", "--data", "/d", "--out", "/o", "--no-zero1")
    assert r.exit_code == 0 and cfg.zero1 is False
    r, cfg = parsed("idm", "--data", "/d", "--out", "/o")
    assert asdict(cfg) == asdict(TrainConfig(phase="idm", data=["/d"], out="/o"))  # the defaults are the fields'


def _one_line(text: str) -> str:
    return re.sub(r"[\s│╭╮╰╯─]+", " ", text)


@pytest.mark.parametrize("argv, says", [
    (["cotrian"], ["PHASE", "expected one of ['coae', 'svp', 'idm', 'cotrain'], got 'cotrian'"]),
    (["cotrain", "--variant", "kasso"], ["--variant", "expected one of ['kaso', 'e2e-pt', 'e2e'], got 'kasso'"]),
    (["coae", "--teacher", "siglip2"], ["--teacher", "expected NAME=DIR, got 'siglip2'"]),
    (["coae", "--dcae-transfer", "zeros"], ["--dcae-transfer", "expected one of ['random', 'copy'], got 'zeros'"]),
    (["idm", "--steps", "0"], ["--steps", "greater than or equal to 1"]),  # typer's own range checks
    (["svp", "--p-goal", "1.5"], ["--p-goal", "less than or equal to 1"]),
])
def test_bad_values_name_the_flag_expected_and_received(parsed, argv, says):
    r, cfg = parsed(*argv[:1], "--data", "/d", "--out", "/o", *argv[1:])
    assert r.exit_code == 2 and cfg is None
    for s in says:
        assert s in _one_line(r.output), r.output


def test_config_errors_are_reported_not_raised(parsed):
    r, cfg = parsed("svp", "--data", "/d", "--out", "/o", "--init-dcae", "/dcae")
    assert r.exit_code == 2 and cfg is None
    assert "error: TrainConfig.init_dcae: only for phase coae, got phase 'svp'" in r.output


# Non-default values in every field that has a flag, over the two (--init and --init-dcae exclude each other).
# An explicit --warmup: a capped default would add a note that the (explicit) parsed-back warmup does not.
ROUND_TRIP = [
    TrainConfig(phase="cotrain", data=["/d1", "/d2"], out="/o", preset="debug", init="/pretrained", steps=300, batch=4,
                lr=5e-4, warmup=20, cooldown=0.2, bf16=True, seed=3, variant="e2e-pt", log_every=7, ckpt_every=100,
                ckpt_minutes=4.5, resume=True, zero1=False, embodiment="aloha", latent_cache="/cache", lpips="/lp",
                teachers={"siglip2": "vlm", "dino": "/m/dino"}, p_goal=0.1, adv_weight=0.0, colour_weight=0.5,
                workers=2, keep_decoded=3, keep_checkpoints=5, latent_stats_samples=8, progress=False,
                dcae_transfer="copy"),
    TrainConfig(phase="coae", data=["/d"], out="/o2", init_dcae="/dcae", zero1=True, cooldown=30, steps=100, warmup=5),
    TrainConfig(phase="idm", data=["/d"], out="/o3", latent_cache="/c", samples=["/s1", "/s2"], samples_share=0.2,
                warmup=50),
]


def test_every_field_nested_included_has_a_flag_or_a_reason():
    names = {f.name for f in cli_fields(TrainConfig)}
    assert names == set(_params())
    for e in walk(TrainConfig):
        if e.is_cli:
            assert e.meta.get("help") and "__".join(e.path) in names, e.label
        else:
            assert e.meta.get("why"), f"{e.label}: not_cli without a reason"


@pytest.mark.parametrize("cfg", ROUND_TRIP, ids=["cotrain", "coae", "idm"])
def test_config_to_argv_parses_back(parsed, cfg):
    argv = to_argv(cfg)
    assert parse_argv(TrainConfig, argv) == cfg
    r, got = parsed(*argv)
    assert r.exit_code == 0, r.output
    assert asdict(got) == asdict(cfg)


def test_the_round_trip_sets_every_flag():
    written = {a for cfg in ROUND_TRIP for a in to_argv(cfg)}
    for f in cli_fields(TrainConfig):
        assert not f.decls or set(f.decls[0].split("/")) & written, f.name
