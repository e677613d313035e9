"""Table II (grasping): ``main(["--quick", "--out", tmp])`` exits 0 and writes its JSON with the
expected keys, counts and a recorded rule; the grasp planner and the grasp judgement are checked
directly on constructed meshes and poses."""

import dataclasses
import json
import math
import pathlib
import sys

import jax
import numpy as np
import pytest
import trimesh

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from helpers import assert_picture, assert_wilson_interval, run_experiment  # noqa: E402

from experiments import table2_grasping as t2  # noqa: E402
from jaxvs import evaluation, trials  # noqa: E402

pytestmark = pytest.mark.slow

OBJECTS = ("zigzag", "pipe", "gear", "cat", "connector")


@pytest.fixture(scope="module")
def table2(tmp_path_factory):
    return run_experiment(t2, tmp_path_factory, "table2", f"{t2.NAME}.json")


@pytest.fixture(scope="module")
def plans():
    return t2.plans(OBJECTS)


def _shifted(plan, dx=0.0, dy=0.0, dz=0.0, yaw_deg=0.0, tilt_deg=0.0):
    """The planned gripper pose moved by (dx, dy, dz) and rotated about its own z (yaw), then x
    (tilt), all in the planned gripper frame."""
    D = np.eye(4)
    a, b = math.radians(yaw_deg), math.radians(tilt_deg)
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    D[:3, :3] = Rz @ Rx
    D[:3, 3] = (dx, dy, dz)
    return plan.T_og @ D


# The experiment's output


def test_table2_exits_zero_with_every_method_and_object(table2):
    rc, _, s = table2
    assert rc == 0
    assert set(s["results"]) == {"ibvs", "pbvs", "ekf"}
    for res in s["results"].values():
        assert list(res["per_object"]) == list(t2.QUICK_TRIALS)
        assert {"sr_mean_of_objects", "sr_pooled", "sr_ci", "n_trials"} <= set(res["average"])
    assert set(s["grasp_plans"]) == set(t2.QUICK_TRIALS)


def test_table2_counts_match_the_trials_asked(table2):
    s = table2[2]
    assert s["sizes"]["trials_per_object"] == t2.QUICK_TRIALS
    total = sum(t2.QUICK_TRIALS.values())
    for m, res in s["results"].items():
        for name, n in t2.QUICK_TRIALS.items():
            assert res["per_object"][name]["n_trials"] == n
        assert res["average"]["n_trials"] == total
        assert len(s["per_trial"][m]["grasp_success"]) == total
    assert [s["per_trial"]["object"].count(n) for n in t2.QUICK_TRIALS] == list(
        t2.QUICK_TRIALS.values()
    )


def test_table2_rates_are_the_counts_with_their_wilson_intervals(table2):
    """Per object and pooled, each SR is its successes over its trials with the 95 % Wilson
    interval of those counts; the successes are the per-trial verdicts'."""
    s = table2[2]
    for m, res in s["results"].items():
        verdicts = np.asarray(s["per_trial"][m]["grasp_success"], bool)
        names = np.asarray(s["per_trial"]["object"])
        entries = list(res["per_object"].values())
        for name, e in res["per_object"].items():
            assert e["n_success"] == int(verdicts[names == name].sum())
            assert e["sr"] == e["n_success"] / e["n_trials"]
            assert_wilson_interval(e["sr_ci"], e["n_success"], e["n_trials"])
        avg = res["average"]
        assert avg["n_success"] == sum(e["n_success"] for e in entries) == int(verdicts.sum())
        assert avg["sr_pooled"] == avg["n_success"] / avg["n_trials"]
        assert_wilson_interval(avg["sr_ci"], avg["n_success"], avg["n_trials"])
        assert avg["sr_mean_of_objects"] == pytest.approx(np.mean([e["sr"] for e in entries]))
        sens = list(res["depth_sensitivity"].values())
        assert sens[0] == pytest.approx(avg["sr_pooled"])
        assert all(a <= b for a, b in zip(sens, sens[1:], strict=False))


def test_table2_records_the_rule_the_setup_and_the_paper(table2):
    s = table2[2]
    rule = s["rule"]
    assert rule["parameters"] == dict(dataclasses.asdict(t2.RULE), angle_limit_deg=16.699)
    assert rule["criteria"] == list(t2.CRITERIA)
    assert s["gripper"]["opening_m"] == pytest.approx(0.08)
    assert {k: s["gripper"][f"{k}_m"] for k in ("opening", "pad_width", "pad_depth")} == (
        dataclasses.asdict(t2.GRIPPER)
    )
    assert s["trial_config"]["max_rotation_deg"] == 105.0
    assert s["condition"] == "normal" and s["world"] == "free"
    assert s["paper"] == json.loads(json.dumps(t2.PAPER_TABLE2))
    assert s["paper"]["avg_percent"] == {"ibvs": 74.4, "pbvs": 73.7, "ekf": 89.9}
    for m, rates in s["paper"]["sr_percent"].items():  # the inferred counts give the printed rates
        for name, r in rates.items():
            k, n = s["paper"]["successes"][m][name], s["paper"]["trials"][name]
            assert abs(100 * k / n - r) < 0.1
    assert_picture(table2[1] / f"{t2.NAME}_sr.png")


def test_table2_per_trial_outcomes_follow_the_recorded_rule(table2):
    """Recompute every trial's verdict from its recorded errors and the plan's tolerances."""
    s = table2[2]
    eps = 0.01  # mm, deg: the JSON's rounding
    for m in s["results"]:
        pt = s["per_trial"][m]
        for i, name in enumerate(s["per_trial"]["object"]):
            tol = s["grasp_plans"][name]
            margins = [
                tol["tol_lateral_mm"] - pt["lateral_mm"][i],
                tol["tol_along_mm"] - pt["along_mm"][i],
                tol["tol_short_mm"] - pt["short_mm"][i],
                pt["fingertip_z_mm"][i],
                tol["tol_yaw_deg"] - pt["yaw_deg"][i],
                tol["tol_tilt_deg"] - pt["tilt_deg"][i],
            ]
            if pt["grasp_success"][i]:
                assert pt["converged"][i] and min(margins) >= -eps
            else:
                assert not pt["converged"][i] or min(margins) <= eps


# The grasp planner


def test_plan_of_a_box_closes_across_its_narrow_side():
    box = trimesh.creation.box(extents=(0.050, 0.018, 0.010))
    box.apply_translation((0.003, -0.002, 0.005))  # resting on z = 0, centre off the origin
    plan = t2.plan_grasp(box, "box", samples=20_000)
    assert plan.width == pytest.approx(0.018, abs=2e-4)
    assert abs(plan.T_og[1, 1]) == pytest.approx(1.0, abs=1e-6)  # jaws close along y_o
    np.testing.assert_allclose(plan.T_og[:3, 2], [0, 0, -1])  # approach from above
    assert plan.contact_top == pytest.approx(0.010, abs=1e-6)
    assert plan.pad_bottom == pytest.approx(0.004, abs=1e-5)  # (10 - 2) / 2 mm
    np.testing.assert_allclose(plan.T_og[:3, 3], [0.003, -0.002, 0.004 + 0.009], atol=2e-4)
    assert plan.lateral_tol == pytest.approx((0.080 - 0.018) / 2 - 0.002, abs=2e-4)
    assert np.allclose(plan.T_og[:3, :3].T @ plan.T_og[:3, :3], np.eye(3))
    assert np.linalg.det(plan.T_og[:3, :3]) == pytest.approx(1.0)


def test_plans_of_the_five_parts_fit_the_hand(plans):
    for name, plan in plans.items():
        lo, hi = t2.objects.get(name).mesh.bounds
        assert 0 < plan.width < 0.080 - 2 * t2.RULE.lateral_margin, name
        assert lo[0] <= plan.T_og[0, 3] <= hi[0] and lo[1] <= plan.T_og[1, 3] <= hi[1], name
        assert plan.lateral_tol > 0 and plan.up_tol > 0 and plan.pad_bottom > 0, name


# The grasp judgement


def test_the_planned_pose_itself_is_a_successful_grasp(plans):
    for plan in plans.values():
        assert t2.judge(plan.T_og, plan)["success"]
        assert not t2.judge(plan.T_og, plan, converged=False)["success"]


def test_a_30_mm_lateral_error_fails_and_the_tolerance_is_the_edge(plans):
    for name in ("gear", "cat", "connector", "zigzag"):
        assert plans[name].lateral_tol < 0.030
        r = t2.judge(_shifted(plans[name], dy=0.030), plans[name])
        assert not r["success"] and not r["ok_lateral"], name
    for plan in plans.values():
        tol = plan.lateral_tol
        assert t2.judge(_shifted(plan, dy=tol - 5e-4), plan)["success"]
        assert not t2.judge(_shifted(plan, dy=-(tol + 5e-4)), plan)["success"]


def test_rotation_limits_yaw_folded_by_the_hands_symmetry(plans):
    plan = plans["gear"]
    r = t2.judge(_shifted(plan, yaw_deg=40.0), plan)
    assert not r["success"] and not r["ok_yaw"] and r["yaw"] == pytest.approx(40.0)
    assert t2.judge(_shifted(plan, yaw_deg=10.0), plan)["success"]
    assert t2.judge(_shifted(plan, yaw_deg=180.0), plan)["success"]  # fingers swap places
    r = t2.judge(_shifted(plan, yaw_deg=170.0), plan)
    assert r["yaw"] == pytest.approx(10.0)
    r = t2.judge(_shifted(plan, tilt_deg=20.0), plan)
    assert not r["ok_tilt"] and not r["success"]


def test_depth_errors_short_of_the_plan_and_into_the_table(plans):
    for plan in plans.values():
        # Positive z_g points down, towards the table: dz > 0 is past the plan.
        assert t2.judge(_shifted(plan, dz=plan.pad_bottom - 2e-4), plan)["success"]
        r = t2.judge(_shifted(plan, dz=plan.pad_bottom + 2e-4), plan)
        assert not r["ok_table"] and not r["success"]
        r = t2.judge(_shifted(plan, dz=-(plan.up_tol + 2e-4)), plan)
        assert not r["ok_short"] and not r["success"]
        assert r["short"] == pytest.approx(plan.up_tol + 2e-4)
        assert t2.judge(_shifted(plan, dz=-(plan.up_tol - 2e-4)), plan)["success"]
    # A 5 deg tilt lowers the far fingertip by 40 mm sin(5 deg) = 3.5 mm: into the table.
    plan = plans["gear"]
    r = t2.judge(_shifted(plan, tilt_deg=5.0), plan)
    assert r["ok_tilt"] and not r["ok_table"]


def _camera(offset, C_extra=np.eye(3)):
    """``T_co`` of a camera 15 cm above the part looking down, shifted by ``offset`` (object
    frame) and turned by ``C_extra`` about its own centre."""
    T_oc = np.eye(4)
    T_oc[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ C_extra
    T_oc[:3, 3] = np.array([0.0, 0.0, 0.15]) + offset
    return np.linalg.inv(T_oc)


def test_a_servo_that_stopped_far_from_the_goal_gives_a_failed_grasp(plans):
    T_cdo = _camera(np.array([0.01, -0.02, 0.0]))
    for plan in plans.values():
        at_goal = t2.actual_grasp(T_cdo, T_cdo, plan.T_og)
        np.testing.assert_allclose(at_goal, plan.T_og, atol=1e-12)
        assert t2.judge(at_goal, plan)["success"]
        # Stopped 2 cm above the goal, converged: the hand closes on air.
        high = t2.actual_grasp(_camera(np.array([0.01, -0.02, 0.02])), T_cdo, plan.T_og)
        r = t2.judge(high, plan, converged=True)
        assert not r["success"] and r["short"] == pytest.approx(0.02)
        # Stopped 3 cm to the side of the goal.
        side = t2.actual_grasp(_camera(np.array([0.04, 0.01, 0.0])), T_cdo, plan.T_og)
        assert not t2.judge(side, plan)["success"]
    # A 2 deg turn of the camera about its x axis (x_o) at the goal swings the TCP, about 15 cm
    # below it, on a circle about that axis: a chord of 2 r sin(1 deg), about 5 mm.
    c, s = math.cos(math.radians(2)), math.sin(math.radians(2))
    tilted = _camera(np.array([0.01, -0.02, 0.0]), np.array([[1, 0, 0], [0, c, -s], [0, s, c]]))
    plan = plans["gear"]
    T_act = t2.actual_grasp(tilted, T_cdo, plan.T_og)
    r = np.linalg.norm((plan.T_og[:3, 3] - np.array([0.01, -0.02, 0.15]))[1:])
    moved = np.linalg.norm(T_act[:3, 3] - plan.T_og[:3, 3])
    assert moved == pytest.approx(2 * r * math.sin(math.radians(1)), rel=1e-9)
    assert moved > 0.004


# The one keyword this experiment added to jaxvs.evaluation.make_batch


def test_make_batch_passes_its_trial_configuration():
    K = evaluation.D435_K
    flat = trials.TrialConfig(max_rotation_deg=0.0)
    b = evaluation.make_batch(jax.random.PRNGKey(3), ["gear"], ["normal"], 4, K, trial_cfg=flat)
    C_co = np.asarray(b.scenario.T_co, float)[:, :3, :3]
    np.testing.assert_allclose(
        C_co, np.broadcast_to(np.diag([1.0, -1.0, -1.0]), C_co.shape), atol=1e-6
    )
    default = evaluation.make_batch(jax.random.PRNGKey(3), ["gear"], ["normal"], 4)
    again = evaluation.make_batch(
        jax.random.PRNGKey(3), ["gear"], ["normal"], 4, trial_cfg=trials.TrialConfig()
    )
    np.testing.assert_array_equal(
        np.asarray(default.scenario.T_co), np.asarray(again.scenario.T_co)
    )
    assert not np.allclose(np.asarray(default.scenario.T_co)[:, :3, :3], C_co, atol=1e-3)
