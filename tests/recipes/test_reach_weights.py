"""recipes.reach_weights: the far reaches of recorded pick demonstrations, weighed from each episode's
task and seed (docs/training.md, "Far reaches")."""

from __future__ import annotations

import json

import pytest

from geact_server.data import open_sources
from geact_server.data.weights import load_episode_weights
from recipes.reach_weights import main, reach
from tests.fixtures.datasets import make_dataset


def test_reach_is_the_distance_from_the_picking_arm():
    near = [reach("pick-red-cube-left", s) for s in range(20)]
    assert all(0.2 < d < 0.8 for d in near)
    # the same layout seen from the other arm: the two distances differ (the cube is nearer one base)
    assert [reach("pick-red-cube-right", s) for s in range(20)] != near
    with pytest.raises(ValueError, match="a pick task with a named arm"):
        reach("place-into-red", 0)


def test_main_weighs_the_far_episodes_of_a_recording(tmp_path, capsys):
    task = "pick-red-cube-left"
    ds = make_dataset(tmp_path / task, episodes=2, length=40)
    far = [i for i, s in enumerate((7, 8)) if reach(task, s) > 0.45]
    assert main(["--data", f"{ds}:7", "--far", "0.45", "--weight", "4", "--out", str(tmp_path / "w.json")]) == 0
    assert json.loads(capsys.readouterr().out)["far"] == len(far)
    w = load_episode_weights(tmp_path / "w.json", open_sources([ds]))
    assert w == {(0, i): 4 for i in far}
    with pytest.raises(ValueError, match="recording.json is missing"):
        main(["--data", str(ds), "--out", str(tmp_path / "x.json")])
