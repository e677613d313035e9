"""Table II (grasping): servo, then a fixed object-specific offset to a grasp pose, judged by the
geometry of a Franka Panda hand, for IBVS, PBVS and EKF-PBVS, side by side with the paper.

Protocol (paper Sec. VI, "Integration in a Grasping Pipeline"). Visual servoing drives the camera
to the desired pose ``T_cdo``; a preprogrammed rigid motion, fixed per object and the same for
every method, then moves the end-effector from the servo target to the grasp pose. The camera and
the gripper are one rigid body (eye-in-hand), so that motion is the same relative motion wherever
servoing stopped: with ``T_og`` the planned gripper pose in the object frame (below),

    T_og_actual = inv(T_co_final) @ T_cdo @ T_og,

whatever the hand-eye transform. Trials: the paper's ranges with initial rotations up to +-105 deg
(``TrialConfig(max_rotation_deg=105)``), under normal conditions: the paper says only that "the
lighting conditions, as well as the desired and initial camera poses, match" its Section VI-A and
mentions no occlusion or clutter for grasping, so the ``normal`` scene (no occluders, NORMAL
detector rates) is used. Per object the paper's trial counts, which it gives only as "19-23": the
table's percentages pin them down (the smallest n that gives all three rates; see
``PAPER_TABLE2``): zigzag 24 (one more than the text's range), pipe 23, gear 23, cat 21, connector
19. Detector: the synthetic scene detector (``jaxvs.detector.scene_detector``), as in the Table I
synthetic experiment; a network-fed version needs keypoints accurate enough to servo on.

Gripper (assumed, not measured): the Franka Hand, parallel jaws with 80 mm maximum opening (2 x 40
mm stroke, Franka's datasheet), finger pads taken as 20 mm wide x 18 mm deep (approximate). Gripper
frame ``g`` as Franka's hand frame: ``z_g`` the approach axis (towards the fingertips), ``y_g`` the
jaw-closing axis, origin (TCP) between the pads at mid pad depth. The hand is symmetric under a
half-turn about ``z_g``.

Grasp planning, from each mesh (:func:`plan_grasp`): approach from above along ``-z_o``; the jaw
axis crosses the part's centre of mass (projected on the table) and is the horizontal direction,
over yaw in 0.5 deg steps, in which the material inside the pads' swept strip (20 mm wide, between
the pads' bottom and top edges) is narrowest; the TCP is centred on that material. The pads touch
the material within 1 mm of either extreme of the strip; ``contact_top`` is the lower of the two
sides' tops. The pads' bottom edge is planned at ``z_b = (contact_top - 2 mm) / 2`` above the table
(at least 1 mm), which makes the depth window symmetric: ``z_b`` to the table, ``z_b`` to less than
2 mm of pad on the part. Surface points: 100,000 area-uniform samples (seed 0) plus the vertices.
Each object's plan (yaw, TCP, width ``w``, ``z_b``, ``contact_top``, tolerances) is in the JSON.

Grasp rule (:func:`judge`): the planned grasp frame expressed in the actual gripper frame,
``G = inv(T_og_actual) @ T_og``, with translation ``p`` (where the part's grasp centre lies between
the actual jaws) and rotation ``R``. Success needs ALL of

1. the servo converged (its stop logic fired within the step cap);
2. across the jaws ``|p_y| <= (80 mm - w) / 2 - 2 mm``: the part lies between the open jaws with
   2 mm to spare, so neither finger lands on it (the closing jaws then centre it);
3. along the pads ``|p_x| <= 10 mm`` (half the pad width): the planned contacts stay on the pads;
4. depth, gripper short of the plan: ``p_z <= contact_top - 2 mm - z_b``: at least 2 mm of pad on
   the contact material;
5. depth, gripper past the plan: the lowest of the eight fingertip corners (``x = +-10 mm``,
   ``y = +-40 mm``, ``z = +9 mm`` in ``g``; finger thickness ignored) stays on or above the table
   ``z_o = 0`` (``z_b`` of slack when untilted; a tilt lowers one fingertip by up to
   ``40 mm sin(tilt)``);
6. yaw about the approach axis (folded modulo 180 deg, the hand's symmetry) and tilt of the
   approach axis each at most ``atan(0.3) = 16.7 deg``: beyond the friction-cone half-angle for
   mu = 0.3 (hard plastic fingertips on a printed part) the contact forces across a misaligned
   part leave the friction cones and the grasp is not antipodal.

This is a geometric judgement of the final relative pose, not contact physics: the MJX world has
contacts off, nothing is closed, lifted or weighed, and pushing, sliding and tipping of the part
are not simulated. Rules 2-3 assume a light part that the closing jaws can slide to centre; the
yaw limit is conservative for the round gear. The same rule judges every method.
"""

from __future__ import annotations

import dataclasses
import math
import sys

import jax
import numpy as np
import trimesh

from experiments import _common as c
from jaxvs import evaluation, metrics, objects, trials

NAME = "table2_grasping"
METHODS = ("ibvs", "pbvs", "ekf")
LABELS = {"ibvs": "IBVS", "pbvs": "PBVS", "ekf": "EKF-PBVS"}
CONDITION = "normal"
MAX_ROTATION_DEG = 105.0
QUICK_TRIALS = {"gear": 3, "connector": 2}

# The paper's Table II (tab_grasping), %, and the trial counts its percentages imply.
PAPER_TABLE2 = {
    "source": "paper .tex, Table II (tab_grasping), real robot (Franka, PVNet keypoints), initial "
    "rotations up to +-105 deg; the text says 19-23 trials per object",
    "sr_percent": {
        "ibvs": {"zigzag": 79.2, "pipe": 69.6, "gear": 78.3, "cat": 71.4, "connector": 73.7},
        "pbvs": {"zigzag": 75.0, "pipe": 56.5, "gear": 86.9, "cat": 76.2, "connector": 73.7},
        "ekf": {"zigzag": 95.8, "pipe": 78.3, "gear": 95.6, "cat": 90.5, "connector": 89.5},
    },
    "avg_percent": {"ibvs": 74.4, "pbvs": 73.7, "ekf": 89.9},
    "trials": {"zigzag": 24, "pipe": 23, "gear": 23, "cat": 21, "connector": 19},
    "successes": {
        "ibvs": {"zigzag": 19, "pipe": 16, "gear": 18, "cat": 15, "connector": 14},
        "pbvs": {"zigzag": 18, "pipe": 13, "gear": 20, "cat": 16, "connector": 14},
        "ekf": {"zigzag": 23, "pipe": 18, "gear": 22, "cat": 19, "connector": 17},
    },
    "trials_note": "not stated per object: the smallest n for which k/n reproduces all three "
    "printed rates (rounded or truncated to 0.1 %; gear's 86.9 and 95.6 are 20/23 and 22/23 "
    "truncated). Zigzag's 79.2 / 75.0 / 95.8 % need n = 24 (19, 18, 23 of 24), one more than "
    "the text's 19-23. The paper's Avg. is the mean of the five per-object rates (74.44, "
    "73.66, 89.94), not the pooled rate.",
}


@dataclasses.dataclass(frozen=True)
class Gripper:
    """Franka Hand geometry, m (assumed: 80 mm opening from the datasheet; pads approximate)."""

    opening: float = 0.080
    pad_width: float = 0.020
    pad_depth: float = 0.018


@dataclasses.dataclass(frozen=True)
class Rule:
    """The grasp tolerance's parameters (module docstring), m and deg."""

    min_tip_height: float = 0.001  # lowest planned height of the pads' bottom edge
    lateral_margin: float = 0.002  # left between a finger and the part as the hand descends
    min_contact: float = 0.002  # pad height that must stay on the contact material
    contact_band: float = 0.001  # material within this of a jaw-side extreme is what a pad touches
    friction_mu: float = 0.3  # fingertip on part; the yaw and tilt limits are atan(mu)

    @property
    def angle_limit_deg(self) -> float:
        return math.degrees(math.atan(self.friction_mu))


GRIPPER = Gripper()
RULE = Rule()


@dataclasses.dataclass(frozen=True)
class GraspPlan:
    """A planned grasp: ``T_og`` (4, 4) the gripper pose in the object frame, ``width`` of the
    material between the pads, ``pad_bottom`` (planned height of the pads' bottom edge above the
    table), ``contact_top`` (height of the lower side's contact material), and the tolerances the
    rule derives from them (m, deg)."""

    name: str
    T_og: np.ndarray
    width: float
    yaw_deg: float
    pad_bottom: float
    contact_top: float
    lateral_tol: float
    along_tol: float
    up_tol: float
    angle_tol_deg: float

    def as_dict(self) -> dict:
        mm = 1e3
        return dict(
            yaw_deg=round(self.yaw_deg, 2),
            tcp_mm=[round(mm * float(x), 2) for x in self.T_og[:3, 3]],
            jaw_axis=[round(float(x), 4) for x in self.T_og[:3, 1]],
            approach_axis=[round(float(x), 4) for x in self.T_og[:3, 2]],
            width_mm=round(mm * self.width, 2),
            pad_bottom_mm=round(mm * self.pad_bottom, 2),
            contact_top_mm=round(mm * self.contact_top, 2),
            tol_lateral_mm=round(mm * self.lateral_tol, 2),
            tol_along_mm=round(mm * self.along_tol, 2),
            tol_short_mm=round(mm * self.up_tol, 2),
            tol_past_mm_untilted=round(mm * self.pad_bottom, 2),
            tol_yaw_deg=round(self.angle_tol_deg, 2),
            tol_tilt_deg=round(self.angle_tol_deg, 2),
            T_og=np.round(self.T_og, 6).tolist(),
        )


def _surface(mesh: trimesh.Trimesh, n: int) -> np.ndarray:
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    return np.concatenate([np.asarray(pts, float), np.asarray(mesh.vertices, float)])


def _narrowest(q, z_bottom, gripper: Gripper, yaws):
    """Over ``yaws`` (rad), the one whose pad strip (through the origin of ``q``, between heights
    ``z_bottom`` and ``z_bottom + pad_depth``) holds the narrowest material: ``(yaw, s_lo, s_hi)``
    with ``s`` along the jaw axis, or None when no strip holds material."""
    band = q[(q[:, 2] >= z_bottom) & (q[:, 2] <= z_bottom + gripper.pad_depth), :2]
    best = None
    for yaw in yaws:
        c, s = math.cos(yaw), math.sin(yaw)
        along = band @ np.array([-s, c])  # x_g
        jaw = band[np.abs(along) <= gripper.pad_width / 2] @ np.array([c, s])  # y_g
        if jaw.size and (best is None or jaw.max() - jaw.min() < best[2] - best[1] - 1e-9):
            best = (float(yaw), float(jaw.min()), float(jaw.max()))
    return best


def plan_grasp(
    mesh: trimesh.Trimesh,
    name: str = "part",
    gripper: Gripper = GRIPPER,
    rule: Rule = RULE,
    samples: int = 100_000,
    yaw_step_deg: float = 0.5,
) -> GraspPlan:
    """The top-down grasp of a part from its mesh (object frame: z up, resting on ``z = 0``).

    The jaw axis crosses the centre of mass and is the yaw at which the material in the pads'
    swept strip is narrowest; the pads' bottom edge sits at ``z_b``, half-way between the table
    and ``min_contact`` below the top of the contact material, so the depth window is symmetric
    (module docstring). Raises ValueError if no strip holds material or the part is too wide for
    the hand or too low for a ``min_contact`` grip.
    """
    q = _surface(mesh, samples)
    com = np.array([*np.asarray(mesh.center_mass, float)[:2], 0.0])
    q = q - com
    yaws = np.radians(np.arange(0.0, 180.0, yaw_step_deg))
    z_b = rule.min_tip_height
    for _ in range(3):  # the strip's band and the pad height depend on each other; settles fast
        best = _narrowest(q, z_b, gripper, yaws)
        if best is None:
            raise ValueError(f"{name}: no material in the pads' band at any yaw")
        yaw, s_lo, s_hi = best
        d = np.array([math.cos(yaw), math.sin(yaw), 0.0])  # jaw-closing axis y_g
        e = np.array([-math.sin(yaw), math.cos(yaw), 0.0])  # along the pads x_g
        strip = (np.abs(q @ e) <= gripper.pad_width / 2) & (q[:, 2] >= z_b)
        s_all = q @ d
        contact_top = min(
            float(q[strip & near, 2].max())
            for near in (s_all <= s_lo + rule.contact_band, s_all >= s_hi - rule.contact_band)
        )
        z_new = max(0.5 * (contact_top - rule.min_contact), rule.min_tip_height)
        if abs(z_new - z_b) < 1e-5:
            break
        z_b = z_new
    width = s_hi - s_lo
    if width > gripper.opening - 2 * rule.lateral_margin:
        raise ValueError(f"{name}: {1e3 * width:.1f} mm is too wide for the hand")
    up_tol = contact_top - rule.min_contact - z_b
    if up_tol <= 0:
        raise ValueError(f"{name}: contact material too low for a {rule.min_contact} m grip")
    T_og = np.eye(4)
    T_og[:3, 0], T_og[:3, 1], T_og[:3, 2] = e, d, (0.0, 0.0, -1.0)
    T_og[:3, 3] = com + d * 0.5 * (s_lo + s_hi)
    T_og[2, 3] = z_b + gripper.pad_depth / 2
    return GraspPlan(
        name=name,
        T_og=T_og,
        width=width,
        yaw_deg=math.degrees(yaw),
        pad_bottom=z_b,
        contact_top=contact_top,
        lateral_tol=(gripper.opening - width) / 2 - rule.lateral_margin,
        along_tol=gripper.pad_width / 2,
        up_tol=up_tol,
        angle_tol_deg=rule.angle_limit_deg,
    )


def plans(names) -> dict[str, GraspPlan]:
    return {n: plan_grasp(objects.get(n).mesh, n) for n in names}


def actual_grasp(T_co_final, T_cdo, T_og) -> np.ndarray:
    """``inv(T_co_final) @ T_cdo @ T_og`` (..., 4, 4), float64: the planned offset from the servo
    target executed from where servoing stopped."""
    T_co_final = np.asarray(T_co_final, float)
    return np.linalg.inv(T_co_final) @ np.asarray(T_cdo, float) @ np.asarray(T_og, float)


def _fingertips(gripper: Gripper) -> np.ndarray:
    x, y, z = gripper.pad_width / 2, gripper.opening / 2, gripper.pad_depth / 2
    return np.array([[sx * x, sy * y, z, 1.0] for sx in (-1, 1) for sy in (-1, 1)])


def judge(T_og_actual, plan: GraspPlan, converged=True, gripper: Gripper = GRIPPER) -> dict:
    """The grasp rule (module docstring) for actual gripper poses ``T_og_actual`` (..., 4, 4).

    Returns a dict of arrays (...,): the errors (``lateral``, ``along``, ``short`` m, positive
    when the gripper stopped short of the plan; ``fingertip_z`` m, the lowest fingertip corner
    above the table; ``yaw``, ``tilt`` deg), one bool per criterion (``ok_*``) and ``success``.
    """
    T_act = np.asarray(T_og_actual, float)
    G = np.linalg.inv(T_act) @ plan.T_og
    p, R = G[..., :3, 3], G[..., :3, :3]
    yaw = np.degrees(np.arctan2(R[..., 1, 0] - R[..., 0, 1], R[..., 0, 0] + R[..., 1, 1]))
    yaw = np.abs((yaw + 90.0) % 180.0 - 90.0)  # the hand is symmetric under a half-turn
    tilt = np.degrees(np.arccos(np.clip(R[..., 2, 2], -1.0, 1.0)))
    tips = np.einsum("...ij,kj->...ki", T_act, _fingertips(gripper))[..., 2]
    out = dict(
        lateral=np.abs(p[..., 1]),
        along=np.abs(p[..., 0]),
        short=p[..., 2],
        fingertip_z=tips.min(-1),
        yaw=yaw,
        tilt=tilt,
    )
    out["ok_converged"] = np.broadcast_to(np.asarray(converged, bool), yaw.shape)
    out["ok_lateral"] = out["lateral"] <= plan.lateral_tol
    out["ok_along"] = out["along"] <= plan.along_tol
    out["ok_short"] = out["short"] <= plan.up_tol
    out["ok_table"] = out["fingertip_z"] >= 0.0
    out["ok_yaw"] = yaw <= plan.angle_tol_deg
    out["ok_tilt"] = tilt <= plan.angle_tol_deg
    ok = np.ones(yaw.shape, bool)
    for k in [k for k in out if k.startswith("ok_")]:
        ok = ok & out[k]
    out["success"] = ok
    return out


CRITERIA = ("converged", "lateral", "along", "short", "table", "yaw", "tilt")


def _summary(success, sel) -> dict:
    s = metrics.summarize(success[sel], *(np.zeros(int(sel.sum())),) * 3)
    return {k: s[k] for k in ("n_trials", "n_success", "sr", "sr_ci")}


def _select(batch, counts: dict[str, int], per_object: int):
    """The first ``counts[name]`` trials of each object of a batch made with ``per_object``."""
    idx = np.concatenate([i * per_object + np.arange(n) for i, n in enumerate(counts.values())])
    return jax.tree.map(lambda x: x[idx], batch)


DEPTH_EXTRA_MM = (0, 1, 2, 3, 4, 5)


def _depth_sensitivity(outcome, obj_id, names, grasp_plans) -> dict:
    """Pooled grasp SR with the short-of-plan tolerance (rule 4) widened by ``DEPTH_EXTRA_MM``,
    every other criterion unchanged: how much of the result the depth budget decides."""
    up_tol = np.array([grasp_plans[n].up_tol for n in names])[obj_id]
    others = np.ones_like(outcome["success"])
    for k in CRITERIA:
        if k != "short":
            others = others & outcome[f"ok_{k}"]
    return {
        f"+{x} mm": float(np.mean(others & (outcome["short"] <= up_tol + 1e-3 * x)))
        for x in DEPTH_EXTRA_MM
    }


def format_side_by_side(summary) -> str:
    names = summary["objects"]
    head = f"{'method':<9} " + " ".join(f"{n:>16}" for n in names) + f" {'avg':>16}"
    lines = ["grasp SR %, ours (paper)", head]
    for m, res in summary["results"].items():
        cells = []
        for n in names:
            o = res["per_object"][n]
            cells.append(f"{100 * o['sr']:5.1f} ({PAPER_TABLE2['sr_percent'][m][n]:4.1f})")
        avg = f"{100 * res['average']['sr_mean_of_objects']:5.1f} "
        avg += f"({PAPER_TABLE2['avg_percent'][m]:4.1f})"
        lines.append(f"{LABELS[m]:<9} " + " ".join(f"{x:>16}" for x in cells) + f" {avg:>16}")
    return "\n".join(lines)


def _figure(summary, path):
    plt = c.plt()
    names = summary["objects"]
    groups = names + ["avg"]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw=dict(width_ratios=[3, 1.2]))
    x = np.arange(len(groups))
    wbar = 0.26
    for j, m in enumerate(summary["results"]):
        res = summary["results"][m]
        per = [res["per_object"][n] for n in names]
        ours = np.array([100 * e["sr"] for e in per] + [100 * res["average"]["sr_mean_of_objects"]])
        ci = 100 * np.array([e["sr_ci"] for e in per])
        err = [np.maximum(ours[:-1] - ci[:, 0], 0), np.maximum(ci[:, 1] - ours[:-1], 0)]
        paper = [PAPER_TABLE2["sr_percent"][m][n] for n in names]
        paper.append(PAPER_TABLE2["avg_percent"][m])
        xs = x + (j - 1) * wbar
        ax.bar(xs, ours, wbar, color=f"C{j}", label=f"{LABELS[m]} (jaxvs, synthetic)")
        ax.errorbar(xs[:-1], ours[:-1], yerr=err, fmt="none", ecolor="k", capsize=2, lw=0.8)
        ax.plot(xs, paper, "kD", ms=4, label="paper (real robot)" if j == 0 else None)
        sens = res["depth_sensitivity"]
        bx.plot(DEPTH_EXTRA_MM, [100 * v for v in sens.values()], "o-", color=f"C{j}")
    ax.set_xticks(x, groups)
    ax.set_ylim(0, 125)
    ax.set_yticks(range(0, 101, 20))
    ax.set_ylabel("grasp success (%)")
    ax.set_title("Table II: grasp SR per object (95 % Wilson CI); avg = mean of objects")
    ax.legend(fontsize=7, loc="upper center", ncol=4)
    bx.set_xlabel("extra depth allowance, short of plan (mm)")
    bx.set_ylabel("pooled grasp SR (%)")
    bx.set_ylim(0, 105)
    bx.set_title("depth budget sensitivity")
    bx.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = c.parser(NAME, __doc__.splitlines()[0])
    p.add_argument(
        "--v-tol-lin",
        type=float,
        default=None,
        help="the servo's stop tolerance on the averaged linear speed, m/s, before the grasp "
        "(default: Table I's, jaxvs.metrics.V_TOL_LIN)",
    )
    args = p.parse_args(argv)
    sizes, timer = c.start(args)
    if args.v_tol_lin is not None:
        sizes.cfg = dataclasses.replace(sizes.cfg, v_tol_lin=float(args.v_tol_lin))
    counts = dict(QUICK_TRIALS) if args.quick else dict(PAPER_TABLE2["trials"])
    names = list(counts)
    grasp_plans = plans(names)
    trial_cfg = trials.TrialConfig(max_rotation_deg=MAX_ROTATION_DEG)
    k_batch, k_run = c.keys(args.seed)
    per_object = max(counts.values())
    full = evaluation.make_batch(k_batch, names, [CONDITION], per_object, trial_cfg=trial_cfg)
    batch = _select(full, counts, per_object)
    obj_id = np.asarray(batch.object_id)
    T_cdo = np.asarray(batch.scenario.T_cdo, float)
    in_view = np.asarray(batch.scenario.in_view)
    summary: dict = dict(experiment=NAME, objects=names, condition=CONDITION, methods=list(METHODS))
    per_trial: dict = {"object": [names[i] for i in obj_id], "in_view": in_view.tolist()}
    results: dict = {}
    for m in METHODS:
        # The same run key for every method: identical measurement noise streams per trial.
        sc, eps = c.episodes(m, batch, k_run, sizes)
        T_final = np.asarray(eps.T_co_final, float)
        conv = np.asarray(sc["converged"], bool)
        rows = []
        for i, n in enumerate(names):
            sel = obj_id == i
            T_act = actual_grasp(T_final[sel], T_cdo[sel], grasp_plans[n].T_og)
            rows.append((sel, judge(T_act, grasp_plans[n], conv[sel])))
        outcome = {k: np.empty(len(obj_id), v.dtype) for k, v in rows[0][1].items()}
        for sel, r in rows:
            for k, v in r.items():
                outcome[k][sel] = v
        ok = outcome["success"]
        entry = dict(per_object={})
        for i, n in enumerate(names):
            sel = obj_id == i
            e = _summary(ok, sel)
            e["servo_converged"] = float(np.mean(conv[sel]))
            e["servo_success_table1_rule"] = float(np.mean(np.asarray(sc["success"])[sel]))
            e["failed_criterion_counts"] = {
                k: int(np.sum(~outcome[f"ok_{k}"][sel])) for k in CRITERIA
            }
            e["short_mm_mean_std"] = [
                round(1e3 * float(np.mean(outcome["short"][sel])), 3),
                round(1e3 * float(np.std(outcome["short"][sel])), 3),
            ]
            entry["per_object"][n] = e
        pooled = _summary(ok, np.ones_like(ok))
        entry["average"] = dict(
            sr_mean_of_objects=float(np.mean([entry["per_object"][n]["sr"] for n in names])),
            sr_pooled=pooled["sr"],
            sr_ci=pooled["sr_ci"],
            n_trials=pooled["n_trials"],
            n_success=pooled["n_success"],
            failed_criterion_counts={k: int(np.sum(~outcome[f"ok_{k}"])) for k in CRITERIA},
            note="sr_mean_of_objects is the paper's Avg. (mean of per-object rates); sr_ci is "
            "the Wilson 95 % interval of the pooled rate sr_pooled",
        )
        entry["depth_sensitivity"] = _depth_sensitivity(outcome, obj_id, names, grasp_plans)
        results[m] = entry
        per_trial[m] = dict(
            grasp_success=ok.tolist(),
            converged=conv.tolist(),
            servo_success_table1_rule=np.asarray(sc["success"], bool).tolist(),
            te_mm=np.round(1e3 * np.asarray(sc["te"], float), 3).tolist(),
            re_deg=np.round(np.degrees(np.asarray(sc["re"], float)), 3).tolist(),
            lateral_mm=np.round(1e3 * outcome["lateral"], 3).tolist(),
            along_mm=np.round(1e3 * outcome["along"], 3).tolist(),
            short_mm=np.round(1e3 * outcome["short"], 3).tolist(),
            fingertip_z_mm=np.round(1e3 * outcome["fingertip_z"], 3).tolist(),
            yaw_deg=np.round(outcome["yaw"], 3).tolist(),
            tilt_deg=np.round(outcome["tilt"], 3).tolist(),
        )
    summary.update(
        results=results,
        detector="synthetic (jaxvs.detector.scene_detector, NORMAL rates); the network-fed "
        "version (rendered images, trained keypoint_net) awaits trained weights (issue 5)",
        world="free",
        seed=args.seed,
        sizes=dict(
            quick=sizes.quick,
            trials_per_object=counts,
            steps=sizes.cfg.steps,
            dt=sizes.cfg.dt,
            chunk=sizes.chunk,
            stop_v_tol_lin_m_s=sizes.cfg.v_tol_lin,
            stop_v_tol_ang_rad_s=sizes.cfg.v_tol_ang,
        ),
        trial_config=dataclasses.asdict(trial_cfg),
        in_view_fraction=float(np.mean(in_view)),
        gripper=dict(
            **{f"{k}_m": v for k, v in dataclasses.asdict(GRIPPER).items()},
            source="Franka Hand: 80 mm max opening (2 x 40 mm, datasheet); pad width and depth "
            "assumed (approximate), finger thickness ignored",
        ),
        rule=dict(
            parameters=dict(
                **dataclasses.asdict(RULE), angle_limit_deg=round(RULE.angle_limit_deg, 3)
            ),
            text=" ".join(
                __doc__[__doc__.index("Grasp rule") : __doc__.index("This is a geometric")].split()
            ),
            judgement="geometric: the final relative pose against the stated tolerances of a "
            "Franka Hand; not MuJoCo contact physics (contacts are off in the MJX world; no "
            "closing, lifting, sliding or tipping is simulated)",
            criteria=list(CRITERIA),
        ),
        grasp_plans={n: pl.as_dict() for n, pl in grasp_plans.items()},
        paper=PAPER_TABLE2,
        per_trial=per_trial,
        note="Grasp SR per object with its Wilson 95 % interval. The paper's numbers are "
        "real-robot grasps; ours are a geometric judgement of simulated servo end poses. The "
        "servo stops once its twist, averaged over 10 frames, is below 5 mm/s (gain 1/s), so it "
        "stops with a few mm of the approach still to go, on the side it came from (above): "
        "short_mm_mean_std per object is that residual along the grasp's approach axis, and "
        "depth_sensitivity gives the SR with the short-of-plan tolerance widened.",
        seconds=timer(),
    )
    print(format_side_by_side(summary))
    path = c.write_json(args.out, f"{NAME}.json", summary)
    _figure(summary, path.replace(".json", "_sr.png"))
    print(f"wrote {path} ({summary['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
