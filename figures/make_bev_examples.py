"""Render a few real-scenario BEV stacks into figures/bev_examples.png (visual check of warp_sp.scenes.bev).

Each row: the three channels (steps t-2, t-1, t, all in the ego frame at t), an RGB composite
(R = t-2, G = t-1, B = t, so moving objects show as coloured fringes) and a north-up world view
of the same scene with the BEV window outlined (ego = black box, obstacles at t = red).

The ego does not run a planner here: it follows the route planner's reference path at its
initial speed (at least 5 m/s), so the images show the encoding, not a planned behaviour.

    python figures/make_bev_examples.py [--out figures/bev_examples.png]
"""
from __future__ import annotations

import argparse
import logging
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon as MplPolygon  # noqa: E402

from warp_sp.scenes.bev import BevConfig, BevRenderer, BevScene, box_corners, ego_pose_stack, load_commonroad  # noqa: E402

from warp_sp.scenes.splits import SHARED_SCENARIOS as SCEN_DIR  # noqa: E402
# (scenario, step t)
EXAMPLES = [("DEU_Flensburg-1_1_T-1", 30), ("DEU_Lohmar-15_1_T-1", 40), ("DEU_Muc-17_1_T-1", 25),
            ("CHN_SIND-7281_1_T-75", 30)]


def route_and_refpath(scenario, pp):
    """(lanelet ids, (P, 2) reference path) from commonroad-route-planner."""
    from commonroad_route_planner.fast_api.fast_api import \
        generate_reference_path_from_scenario_and_planning_problem as plan
    rp = plan(scenario, pp)
    return list(rp.lanelet_ids), np.asarray(rp.reference_path, dtype=np.float64)


def ego_history_along(ref: np.ndarray, v: float, n: int) -> np.ndarray:
    """(n, 3) poses [x, y, heading] moving along ref at speed v [m/s], dt = 0.1 s."""
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(ref, axis=0), axis=1))]
    sk = np.minimum(np.arange(n) * 0.1 * v, s[-1] - 1e-3)
    x, y = np.interp(sk, s, ref[:, 0]), np.interp(sk, s, ref[:, 1])
    j = np.clip(np.searchsorted(s, sk, side="right") - 1, 0, len(ref) - 2)
    d = ref[j + 1] - ref[j]
    return np.stack([x, y, np.arctan2(d[:, 1], d[:, 0])], axis=1)


def world_view(ax, scene: BevScene, pose, step: int, cfg: BevConfig) -> None:
    """North-up plot in coordinates relative to scene.origin (UTM maps have huge world x, y)."""
    pose = np.array([pose[0] - scene.origin[0], pose[1] - scene.origin[1], pose[2]])
    o = np.zeros(2)
    for p in scene.lanelet_polys:
        ax.add_patch(MplPolygon(p + o, closed=True, fc="0.85", ec="0.6", lw=0.3))
    for p in scene.route_polys:
        ax.add_patch(MplPolygon(p + o, closed=True, fc="#9ecae1", ec="#6baed6", lw=0.3))
    if len(scene.ref_path):
        ax.plot(*(scene.ref_path + o).T, color="#3182bd", lw=0.8)
    t = min(step, scene.n_steps - 1)
    for b in scene.obstacle_boxes[t][scene.obstacle_valid[t]].astype(np.float64):
        b[:2] += o
        ax.add_patch(MplPolygon(box_corners(b), closed=True, fc="red", ec="darkred", lw=0.3))
    ax.add_patch(MplPolygon(box_corners(np.array([*pose, cfg.ego_length, cfg.ego_width])), closed=True, fc="k"))
    h = cfg.extent_m / 2
    win = box_corners(np.array([pose[0], pose[1], pose[2], 2 * h, 2 * h]))
    ax.add_patch(MplPolygon(win, closed=True, fill=False, ec="green", lw=1.0))
    c, s = np.cos(pose[2]), np.sin(pose[2])
    ax.annotate("", xy=(pose[0] + 15 * c, pose[1] + 15 * s), xytext=(pose[0], pose[1]),
                arrowprops=dict(arrowstyle="->", color="green"))
    ax.set_xlim(pose[0] - 1.2 * h * 1.42, pose[0] + 1.2 * h * 1.42)
    ax.set_ylim(pose[1] - 1.2 * h * 1.42, pose[1] + 1.2 * h * 1.42)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=5)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(Path(__file__).with_name("bev_examples.png")))
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    logging.disable(logging.WARNING)
    cfg = BevConfig()
    rows = []
    for name, step in EXAMPLES:
        f = SCEN_DIR / f"{name}.xml.gz"
        if not f.exists():
            print(f"skip {name}: not found")
            continue
        sc, pps = load_commonroad(f)
        pp = next(iter(pps.planning_problem_dict.values()))
        ids, ref = route_and_refpath(sc, pp)
        scene = BevScene.from_commonroad(sc, ids, ref)
        r = BevRenderer(scene, cfg)
        hist = ego_history_along(ref, max(float(pp.initial_state.velocity), 5.0), step + 1)
        poses = ego_pose_stack(hist, step)
        img = r.render(step, poses)
        rows.append((name, step, scene, poses[-1], img, int(scene.obstacle_valid[min(step, scene.n_steps - 1)].sum())))
        print(f"{name} t={step}: obstacles present {rows[-1][-1]}, values {np.unique(img).tolist()}")

    fig, axes = plt.subplots(len(rows), 5, figsize=(15, 3.1 * len(rows)), squeeze=False)
    for i, (name, step, scene, pose, img, nobs) in enumerate(rows):
        for k in range(3):
            ax = axes[i, k]
            ax.imshow(img[k], cmap="gray", vmin=0, vmax=255, interpolation="nearest")
            ax.plot([128], [128], "+", color="orange", ms=6, mew=0.8)
            ax.set_title(f"{name}\nchannel {k}: step {max(step - 2 + k, 0)}" if k == 0 else
                         f"channel {k}: step {max(step - 2 + k, 0)}", fontsize=7)
            ax.set_xticks([0, 128, 255]); ax.set_yticks([0, 128, 255]); ax.tick_params(labelsize=5)
        axes[i, 3].imshow(np.moveaxis(img, 0, -1), interpolation="nearest")
        axes[i, 3].set_title("RGB = (t-2, t-1, t)", fontsize=7)
        axes[i, 3].set_xticks([]); axes[i, 3].set_yticks([])
        world_view(axes[i, 4], scene, pose, step, cfg)
        axes[i, 4].set_title(f"world - origin {scene.origin.round().astype(int).tolist()} (north up)\n{nobs} obstacles at t",
                             fontsize=7)
    fig.suptitle("BEV stacks: 100 m x 100 m, 256 px, ego at centre heading up, ego-left = image-left; "
                 "off-road 0, lanelet 51, route 102, ref path 153, ego 204, obstacles 255", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
