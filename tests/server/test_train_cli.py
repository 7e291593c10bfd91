"""`geact train`'s command line is TrainConfig's fields (tyro, geact_server/tyro_cli.py): every field
has its flag, a new field gets one, and a command line parses into the TrainConfig it always did."""

import dataclasses
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated

import pytest
import typer
from typer.testing import CliRunner
from tyro.conf import Suppress, UseAppendAction

import geact_server.training.loop as loop
from geact_server.training import TrainConfig
from geact_server.training.cli import register
from geact_server.tyro_cli import bounded, flags, parse, to_argv


def _app() -> typer.Typer:
    app = typer.Typer()
    register(app)

    @app.command()
    def other():  # a second command so typer keeps `train` as a subcommand
        pass

    return app


def _spellings(cls=TrainConfig) -> set[str]:
    return {s for f in flags(cls) for s in f.spellings}


def test_every_train_config_field_is_a_flag():
    """Fails when a TrainConfig field has no `geact train` flag or no help, unless it is derived
    (init=False) or says why it has none (tyro.conf.Suppress, its docstring the reason)."""
    by_field = {f.path[0]: f for f in flags(TrainConfig)}
    for f in dataclasses.fields(TrainConfig):
        if not f.init:
            assert f.name not in by_field
            continue
        flag = by_field[f.name]
        assert flag.doc, f"TrainConfig.{f.name} has no help text"
        assert not flag.suppressed or flag.doc.startswith("No flag: "), f"TrainConfig.{f.name}: no reason"
        if not flag.positional:
            assert flag.flag == ("--teacher" if f.name == "teachers" else "--" + f.name.replace("_", "-"))


def test_todays_flag_spellings_stay():
    """The flags recipes/jobs.py (and so the running recipes) pass, and those the docs list."""
    opts = _spellings()
    for flag in ("--preset --out --steps --batch --lr --warmup --no-progress --log-every --ckpt-every "
                 "--ckpt-minutes --data --init --latent-cache --resume --variant --adv-weight --colour-weight "
                 "--latent-stats-samples --cooldown --bf16 --seed --zero1 --no-zero1 --embodiment --lpips "
                 "--teacher --init-dcae --dcae-transfer --keep-decoded --progress "
                 "--workers --keep-checkpoints --p-goal --samples --samples-share").split():
        assert flag in opts, flag
    repeatable = {f.flag for f in flags(TrainConfig) if f.lowered.action == "append"}
    assert repeatable == {"--data", "--samples", "--teacher"}
    assert [f.flag for f in flags(TrainConfig) if f.positional] == ["phase"]


def test_a_new_field_is_a_new_flag():
    @dataclass
    class Wider(TrainConfig):
        new_knob: Annotated[int, bounded(int, lo=2)] = 7
        """a knob added later"""
        tags: Annotated[list[str], UseAppendAction] = field(default_factory=list)
        """repeatable"""
        no_flag: Annotated[str, Suppress] = "x"
        """No flag: set by the program."""

    by = {f.flag: f for f in flags(Wider)}
    assert by["--new-knob"].default == 7 and by["--new-knob"].doc == "a knob added later"
    assert by["--tags"].lowered.action == "append" and by["--no-flag"].suppressed
    got = parse(Wider, ["idm", "--data", "/d", "--out", "/o", "--new-knob", "3", "--tags", "a", "--tags", "b"])
    assert (got.new_knob, got.tags, got.no_flag) == (3, ["a", "b"], "x")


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
    """The command line recipes/jobs.py builds, as the hand-written options turned it into a TrainConfig."""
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
    (["cotrian"], ["'cotrian'", "'coae', 'svp', 'idm', 'cotrain'"]),
    (["cotrain", "--variant", "kasso"], ["--variant", "'kasso'", "'kaso', 'e2e-pt', 'e2e'"]),
    (["coae", "--teacher", "siglip2"], ["--teacher", "expected NAME=DIR, got 'siglip2'"]),
    (["coae", "--dcae-transfer", "zeros"], ["--dcae-transfer", "'zeros'", "'random', 'copy'"]),
    (["idm", "--steps", "0"], ["--steps", "expected an integer >= 1, got 0"]),  # the ranges, checked as parsed
    (["svp", "--p-goal", "1.5"], ["--p-goal", "<= 1, got 1.5"]),
])
def test_bad_values_name_the_flag_expected_and_received(parsed, argv, says):
    r, cfg = parsed(*argv[:1], "--data", "/d", "--out", "/o", *argv[1:])
    assert r.exit_code == 2 and cfg is None
    for s in says:
        assert s in _one_line(r.output), r.output


def test_config_errors_are_reported_not_raised(parsed):
    r, cfg = parsed("svp", "--data", "/d", "--out", "/o", "--init-dcae", "/dcae")
    assert r.exit_code == 2 and cfg is None
    assert "TrainConfig.init_dcae: only for phase coae, got phase 'svp'" in _one_line(r.output)
    r, cfg = parsed("svp", "--out", "/o")  # --data is required
    assert r.exit_code == 2 and cfg is None and "--data DIR" in _one_line(r.output)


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
                warmup=50, episode_weights="/w.json"),
]


@pytest.mark.parametrize("cfg", ROUND_TRIP, ids=["cotrain", "coae", "idm"])
def test_config_to_argv_parses_back(parsed, cfg):
    argv = to_argv(cfg)
    assert parse(TrainConfig, argv) == cfg
    r, got = parsed(*argv)
    assert r.exit_code == 0, r.output
    assert asdict(got) == asdict(cfg)


def test_the_round_trip_sets_every_flag():
    written = {a for cfg in ROUND_TRIP for a in to_argv(cfg)}
    for f in flags(TrainConfig):
        assert f.positional or set(f.spellings) & written, f.flag
