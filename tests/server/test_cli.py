"""The `geact` CLI: models --json keys, bench --json shape, demo."""

import json

from typer.testing import CliRunner

from geact_cli import app

runner = CliRunner()


def test_models_json():
    r = runner.invoke(app, ["models", "--preset", "paper", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    for k in ("coae", "svp", "idm", "vlm"):
        assert "params" in d[k]
    assert {"blocks", "width", "tokens_per_view"} <= set(d["svp"]) and d["coae"]["latent_shape"] == [512, 4, 6]


def test_models_wrong_preset_suggests():
    r = runner.invoke(app, ["models", "--preset", "papr"])
    assert r.exit_code != 0 and "paper" in r.output


def test_bench_json_shape():
    r = runner.invoke(app, ["bench", "--preset", "debug", "--dtype", "fp32", "--repeats", "2",
                            "--euler-steps", "3", "--no-train", "--runtime", "eager,default", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output.strip().splitlines()[-1])
    (res,) = out["dtypes"]
    assert res["preset"] == "debug" and res["dtype"] == "fp32"
    assert set(res["stages"]) == {"grounding", "encode", "plan", "idm", "total"}
    assert {"p50", "p90"} == set(res["stages"]["total"])
    assert res["svp_one_step_speedup"] > 0 and res["peak_rss_mb"] > 0
    side = out["runtimes"]
    assert side["baseline"] == "eager" and set(side["runtimes"]) == {"eager", "default"}
    assert side["runtimes"]["eager"]["speedup"] == 1.0
    assert set(side["runtimes"]["eager"]["stages"]) == set(res["stages"])
    assert {"p50", "p90"} == set(side["runtimes"]["eager"]["stages"]["total"])
    # the same weights and seeds: the runtimes differ in speed, not in actions
    assert side["runtimes"]["default"]["max_abs_action_diff"] < 1e-4


def test_bench_compiles_nothing_by_default():
    """`geact bench --preset small`, the README's everyday command, compiled twice before it timed
    anything; the compiled runtimes are asked for by name now (its --help says how)."""
    import typer

    from geact_server.runtime import get_runtime

    params = {p.name: p for p in typer.main.get_command(app).commands["bench"].params}
    default = params["runtime"].default.split(",")
    assert default and not any(get_runtime(r).compile for r in default)
    assert "compiled-cpp" in params["runtime"].help


def test_bench_wrong_runtime_names_the_choices():
    r = runner.invoke(app, ["bench", "--preset", "debug", "--runtime", "eagr"])
    assert r.exit_code != 0 and "eager" in r.output


def test_demo_json():
    r = runner.invoke(app, ["demo", "--preset", "debug", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output.strip().splitlines()[-1])
    assert len(d["actions"]) == 52 and len(d["actions"][0]) == 14 and "total" in d["timing_ms"]


def test_version_names_the_packages_and_the_wire_protocol():
    from typer.testing import CliRunner

    from geact_proto import PROTOCOL_VERSION

    from geact_cli import app

    r = CliRunner().invoke(app, ["--version"])
    assert r.exit_code == 0 and r.output.startswith("geact ") and f"wire protocol {PROTOCOL_VERSION}" in r.output
    assert "not installed" not in r.output, r.output
