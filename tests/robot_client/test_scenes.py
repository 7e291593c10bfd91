"""Every task's scene compiles and survives one second of random actions without a MuJoCo warning."""

from __future__ import annotations

import numpy as np
import pytest

from geact_proto import IMAGE_SIZE, get_embodiment

from robot_client.sim.env import VIEWS, SimEnv
from robot_client.sim.robot import HOME
from robot_client.sim.scene import CONTROL_DT, SUBSTEPS
from robot_client.tasks import OOD, all_tasks, task_names

OOD_ALL = OOD(lighting=True, table_texture=True, distractors=2, position_scale=1.2)


@pytest.mark.parametrize("name", task_names())
@pytest.mark.parametrize("ood", [OOD(), OOD_ALL], ids=["nominal", "ood"])
def test_scene_steps_one_second_without_warnings(name, ood):
    from robot_client.tasks import get_task
    ep = get_task(name).episode(0, ood)
    env = SimEnv(ep.scene, render=False)
    rng = np.random.default_rng(0)
    lo, hi = env.robot.limits
    q = HOME.copy()
    for _ in range(round(1.0 / CONTROL_DT)):
        # Random but bounded joint targets: large jumps are what provokes instabilities.
        q = np.clip(q + rng.normal(0, 0.05, q.shape).astype(np.float32), lo, hi)
        env.step(q)
    assert env.warnings() == {}
    assert np.isfinite(env.data.qpos).all()
    for o in ep.scene.objects:  # nothing fell through the table or flew off
        assert -0.01 < env.object_pos(o.name)[2] < 0.5, o.name


def test_registry_covers_the_issue():
    families = {t.family for t in all_tasks()}
    assert families == {"pick", "place", "pass", "push", "grounding"}
    grounding = {t.tags[-1] for t in all_tasks("grounding")}
    assert grounding == {"identity", "colour", "size", "shape", "position", "order"}
    assert {f"pick-{c}-cube-{a}" for c in ("red", "green", "blue") for a in ("left", "right")} <= set(task_names())


def test_episodes_are_seeded():
    from robot_client.tasks import get_task
    t = get_task("ground-order")
    assert t.episode(3) == t.episode(3)
    assert any(t.episode(3).scene != t.episode(s).scene for s in range(4, 8))


def test_views_match_the_embodiment_and_clamping():
    emb = get_embodiment("aloha")
    assert VIEWS == emb.views
    env = SimEnv(all_tasks()[0].episode(0).scene)
    images = env.render()
    assert list(images) == list(emb.views)
    assert all(im.shape == (*IMAGE_SIZE, 3) and im.dtype == np.uint8 for im in images.values())
    assert images["top"].std() > 5  # not a blank frame
    lo, hi = env.robot.limits
    env.step(np.full(14, 100.0, np.float32))
    assert np.all(env.last_action <= hi) and np.all(env.last_action >= lo)
    assert env.model.opt.timestep * SUBSTEPS == pytest.approx(CONTROL_DT)
    assert env.model.vis.quality.offsamples == 0
    env.close()
