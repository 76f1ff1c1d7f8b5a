"""The closed loop's exact checks of executed poses on the device: ``kernels.episode`` for P slots.

``StepChecker`` holds the tables of up to ``capacity`` cached scenes (``scene_tables``: obstacles,
lanelet area, goal; packed once per scene and kept on it) on one Warp device and checks one
executed pose per slot in one launch (``check``): collision, rectangle and centre distances, time
to collision, the road test and the goal test, all in float64.  ``warp_sp.sim.closed_loop.Episode``
asks it after every step, through its slot (``SlotChecks``); the per-scenario loop uses a one-slot
checker, the lockstep loop one checker for all its slots, on the evaluator's device (CPU or CUDA).
The NumPy functions of ``warp_sp.scenes.geometry`` / ``warp_sp.scenes.goal`` (the cached scene's
methods) are the reference that ``tests/test_episode_checks.py`` holds the kernels against.

Scenes built from CommonRoad (``warp_sp.scenes.scenario.Scene``) have no lanelet-area table: their
checks stay CommonRoad's and shapely's (``supports_tables``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from ..scenes.goal import ANGLE_INTERVAL_ERROR, GoalArrays
from ..scenes.scenario import EGO_LENGTH, EGO_WIDTH

#: attribute a scene keeps its packed tables under (built on first use)
_TABLES_ATTR = "_step_check_tables"
#: crossing slots per footprint edge of the road test to start with (grown on demand)
SCRATCH_START = 64


def supports_tables(scene) -> bool:
    """Whether the scene has the array tables the kernels check against (a cached scene)."""
    return hasattr(scene, "lanelet_area") and isinstance(getattr(scene, "goal", None), GoalArrays)


def scene_tables(scene) -> dict:
    """The scene's check tables as NumPy arrays (float64 / int32), packed once and kept on the scene."""
    t = getattr(scene, _TABLES_ATTR, None)
    if t is not None:
        return t
    ob = scene.obstacles
    S, M = ob.valid.shape
    pose = np.zeros((S * M, 3), np.float64)
    pose[:, :2] = ob.center.reshape(-1, 2)
    pose[:, 2] = ob.heading.reshape(-1)
    area = scene.lanelet_area
    lens = np.bincount(area.poly, minlength=area.n).astype(np.int32) if area.n else np.zeros(0, np.int32)
    first = np.zeros(area.n, np.int32)
    if area.n:
        first[1:] = np.cumsum(lens)[:-1]
    g = scene.goal
    rings, spans, n = [], [], 0
    for k in range(len(g.ring_state)):
        r = g.ring_xy[g.ring_offsets[k]: g.ring_offsets[k + 1]]
        if len(r) and np.array_equal(r[0], r[-1]):  # as points_in_polygon: the closing vertex dropped
            r = r[:-1]
        rings.append(r)
        spans.append((n, len(r), int(g.ring_state[k])))
        n += len(r)
    t = {
        "ob_pose": pose, "ob_valid": ob.valid.reshape(-1).astype(np.int32),
        "ob_dim": np.stack([ob.length, ob.width], 1).astype(np.float64).reshape(-1, 2), "S": S, "M": M,
        "poly_edge": np.stack([first, lens], 1).astype(np.int32).reshape(-1, 2),
        "poly_box": np.asarray(area.pbox, np.float64).reshape(-1, 4),
        "edge_a": np.asarray(area.ea, np.float64).reshape(-1, 2), "edge_b": np.asarray(area.eb, np.float64).reshape(-1, 2),
        "edge_box": np.asarray(area.ebox, np.float64).reshape(-1, 4),
        "goal_iv": np.asarray(g.intervals, np.float64).reshape(-1, 6),
        "goal_has_pos": np.asarray(g.has_position, np.int32).reshape(-1),
        "ring_span": np.asarray(spans, np.int32).reshape(-1, 3),
        "ring_xy": (np.concatenate(rings) if rings else np.zeros((0, 2))).astype(np.float64).reshape(-1, 2),
        "circle": np.asarray(g.circles, np.float64).reshape(-1, 4),
        "dt": float(scene.dt), "dt_ratio": float(scene.dt) / float(scene.dt_source),
    }
    setattr(scene, _TABLES_ATTR, t)
    return t


@dataclass(frozen=True)
class PoseCheck:
    """The checks of one executed pose (what ``Episode`` decides the step with)."""

    hit: bool  # the ego rectangle overlaps an obstacle's
    off_road: bool  # the footprint leaves the lanelet area by more than 0.3 m
    goal: bool  # CommonRoad's goal test holds
    goal_error: bool  # a goal orientation interval wider than pi (CommonRoad's AngleInterval asserts)
    min_rect: float  # [m] smallest rectangle distance (inf: no obstacle)
    ttc: float  # [s] constant-velocity time to collision (inf: none)
    center_dist: float  # [m] row 0's smallest centre distance at the step before (inf: no obstacle)


#: the EpisodeTables fields: (table key, Warp dtype name, NumPy dtype, columns; 0: a plain array)
_FIELDS = (("ob_pose", "vec3d", np.float64, 3), ("ob_valid", "int32", np.int32, 0), ("ob_dim", "vec2d", np.float64, 2),
           ("poly_edge", "vec2i", np.int32, 2), ("poly_box", "vec4d", np.float64, 4),
           ("edge_a", "vec2d", np.float64, 2), ("edge_b", "vec2d", np.float64, 2), ("edge_box", "vec4d", np.float64, 4),
           ("goal_iv", "float64", np.float64, 6), ("goal_has_pos", "int32", np.int32, 0),
           ("ring_span", "vec3i", np.int32, 3), ("ring_xy", "vec2d", np.float64, 2), ("circle", "vec4d", np.float64, 4))


class StepChecker:
    """The scenes of up to ``capacity`` slots on one device, checked by ``kernels.episode``.

    ``assign(slot, scene)`` puts a scene in a slot (uploaded at the next check, all slots' tables
    together: a lockstep refill assigns many slots, then uploads once); ``check`` checks one pose
    per given slot in one launch; ``off_road`` tests free rectangles of given slots."""

    def __init__(self, device="cpu", capacity: int = 1, ego_length: float = EGO_LENGTH,
                 ego_width: float = EGO_WIDTH):
        import warp as wp

        from kernels import episode as K

        if not (isinstance(capacity, int) and capacity >= 1):
            raise ValueError(f"StepChecker: capacity must be an int >= 1, got {capacity!r}")
        self._wp, self._K = wp, K
        self.device = wp.get_device(device)
        self.capacity = capacity
        self.ego_length, self.ego_width = float(ego_length), float(ego_width)
        self._scenes: list = [None] * capacity
        self._dirty = True
        self._tab = None
        self.uploads = 0  # table uploads so far (a refill of many slots is one)
        self._scratch = wp.zeros((capacity, SCRATCH_START), dtype=wp.float64, device=self.device)
        from kernels.launch import LaunchCache
        self._launches = LaunchCache()
        # one input row and one output row per slot; on the CPU the host views are the arrays
        # themselves, on CUDA page-locked copies (one copy each way per check)
        self._in = wp.zeros((capacity, K.N_IN), dtype=wp.float64, device=self.device)
        self._res = wp.zeros((capacity, K.N_OUT), dtype=wp.float64, device=self.device)
        self._need = wp.zeros(capacity, dtype=int, device=self.device)
        if self.device.is_cpu:
            self._in_host, self._res_host = self._in, self._res
        else:
            self._in_host = wp.zeros((capacity, K.N_IN), dtype=wp.float64, device="cpu", pinned=True)
            self._res_host = wp.zeros((capacity, K.N_OUT), dtype=wp.float64, device="cpu", pinned=True)
        self._in_np, self._res_np = self._in_host.numpy(), self._res_host.numpy()

    # -- tables ------------------------------------------------------------------------------------
    def assign(self, slot: int, scene) -> None:
        if not 0 <= slot < self.capacity:
            raise IndexError(f"StepChecker.assign: slot {slot} outside 0..{self.capacity - 1}")
        if not supports_tables(scene):
            raise TypeError(f"StepChecker: {type(scene).__name__} has no check tables (a cached scene has)")
        scene_tables(scene)  # packed now, on the host
        self._scenes[slot] = scene
        self._dirty = True

    def _sync(self) -> None:
        if not self._dirty:
            return
        self._tab = self._build(self._scenes)
        self._dirty = False
        self.uploads += 1

    def _slot_tables(self, slot: int) -> tuple:
        """(tables, slot index in them) for a query of one slot: the uploaded tables when they are
        current, else the slot's scene alone (a refill's episodes find their goal before the one
        upload of all slots)."""
        if not self._dirty:
            return self._tab, slot
        if self._scenes[slot] is None:
            raise IndexError(f"StepChecker: slot {slot} holds no scene")
        return self._build([self._scenes[slot]]), 0

    def _build(self, scenes: list):
        """``kernels.episode.EpisodeTables`` of ``scenes`` (slot p: scenes[p], None: empty) on the device."""
        wp, K = self._wp, self._K
        tabs = [None if s is None else scene_tables(s) for s in scenes]
        slot_i = np.zeros((len(scenes), K.N_SLOT_I), np.int32)
        slot_f = np.zeros((len(scenes), K.N_SLOT_F), np.float64)
        parts = {f[0]: [] for f in _FIELDS}
        at = {f[0]: 0 for f in _FIELDS}
        cols = ((int(K.SLOT_OB_FIRST), "ob_pose"), (int(K.SLOT_DIM_FIRST), "ob_dim"),
                (int(K.SLOT_POLY_FIRST), "poly_edge"), (int(K.SLOT_GOAL_FIRST), "goal_iv"),
                (int(K.SLOT_RING_FIRST), "ring_span"), (int(K.SLOT_CIRC_FIRST), "circle"))
        for p, t in enumerate(tabs):
            if t is None:
                continue
            for col, key in cols:
                slot_i[p, col] = at[key]
            slot_i[p, K.SLOT_OB_M], slot_i[p, K.SLOT_OB_STEPS] = t["M"], t["S"]
            slot_i[p, K.SLOT_POLY_N] = len(t["poly_edge"])
            slot_i[p, K.SLOT_GOAL_N] = len(t["goal_iv"])
            slot_i[p, K.SLOT_RING_N] = len(t["ring_span"])
            slot_i[p, K.SLOT_CIRC_N] = len(t["circle"])
            slot_f[p] = (t["dt"], t["dt_ratio"], self.ego_length, self.ego_width)
            edge0, ring0, goal0 = at["edge_a"], at["ring_xy"], at["goal_iv"]
            for key, *_ in _FIELDS:
                a = t[key]
                if key == "poly_edge":
                    a = a + np.array([edge0, 0], np.int32)
                elif key == "ring_span":
                    a = a + np.array([ring0, 0, goal0], np.int32)
                elif key == "circle":
                    a = a.copy()
                    a[:, 0] += goal0
                parts[key].append(a)
                at[key] += len(a)
        tab = K.EpisodeTables()
        tab.slot_i = wp.array(slot_i, dtype=int, device=self.device)
        tab.slot_f = wp.array(slot_f, dtype=wp.float64, device=self.device)
        for key, kind, np_dt, cols in _FIELDS:
            a = np.concatenate(parts[key]) if parts[key] else np.zeros((0, cols) if cols else 0, np_dt)
            if len(a) == 0:  # a dummy row: the kernels never read it (every count is 0)
                a = np.zeros((1, cols) if cols else 1, np_dt)
            dtype = int if kind == "int32" else getattr(wp, kind)
            setattr(tab, key, wp.array(np.ascontiguousarray(a, np_dt), dtype=dtype, device=self.device))
        return tab

    def _grow_scratch(self, need: int) -> None:
        cap = max(int(need), 2 * int(self._scratch.shape[1]))
        self._scratch = self._wp.zeros((self.capacity, cap), dtype=self._wp.float64, device=self.device)

    # -- checks ------------------------------------------------------------------------------------
    def check(self, slots: Sequence[int], pose: np.ndarray, step: Sequence[int], row0: np.ndarray) -> list:
        """``PoseCheck`` of each given slot's pose [x, y, heading, v] at absolute ``step`` and of its
        row 0 [x, y] (centre distance at step - 1); slots must be distinct."""
        wp, K = self._wp, self._K
        self._sync()
        slots = np.asarray(slots, np.int64).reshape(-1)
        if len(slots) == 0:
            return []
        if len(np.unique(slots)) != len(slots):
            raise ValueError("StepChecker.check: a slot is listed twice")
        inp = self._in_np
        n = int(slots.max()) + 1
        inp[:n, K.IN_ACTIVE] = 0.0
        inp[slots, :4] = np.asarray(pose, np.float64).reshape(-1, 4)
        inp[slots, 4:6] = np.asarray(row0, np.float64).reshape(-1, 2)
        inp[slots, K.IN_STEP] = np.asarray(step, np.int64).reshape(-1)
        inp[slots, K.IN_ACTIVE] = 1.0
        if not self.device.is_cpu:
            wp.copy(self._in, self._in_host, count=n * K.N_IN)
        while True:  # a road test that ran out of crossing slots: all again, with more (pure kernels)
            K.launch_check_poses(self._tab, self._in, self._res, self._need, self._scratch, n, self.device,
                                 self._launches)
            if not self.device.is_cpu:
                wp.copy(self._res_host, self._res, count=n * K.N_OUT)
                wp.synchronize_device(self.device)
            res = self._res_np[slots]
            flags = res[:, K.OUT_FLAGS].astype(np.int64)
            if not (flags & int(K.OVERFLOW)).any():
                break
            self._grow_scratch(int(self._need.numpy().max()))
        big = 1.0e299
        out = []
        for f, mr, tt, cd in zip(flags.tolist(), res[:, K.OUT_MIN_RECT].tolist(), res[:, K.OUT_TTC].tolist(),
                                 res[:, K.OUT_CENTER].tolist()):
            out.append(PoseCheck(hit=bool(f & int(K.HIT)), off_road=bool(f & int(K.OFF_ROAD)),
                                 goal=bool(f & int(K.GOAL)), goal_error=bool(f & int(K.GOAL_ERROR)),
                                 min_rect=math.inf if mr > big else mr, ttc=math.inf if tt > big else tt,
                                 center_dist=math.inf if cd > big else cd))
        return out

    def off_road(self, slot: int, x: float, y: float, heading: float, length: float, width: float) -> bool:
        """The road test of one free rectangle [m, rad] against ``slot``'s lanelet area."""
        wp, K = self._wp, self._K
        tab, slot = self._slot_tables(slot)
        while True:
            sl = wp.array(np.array([slot], np.int32), dtype=int, device=self.device)
            rect = wp.array(np.array([[x, y, heading, width]], np.float64), dtype=wp.vec4d, device=self.device)
            ln = wp.array(np.array([length], np.float64), dtype=wp.float64, device=self.device)
            out = wp.zeros(1, dtype=int, device=self.device)
            need = wp.zeros(self.capacity, dtype=int, device=self.device)
            K.launch_rect_off_road(tab, sl, rect, ln, out, need, self._scratch, 1, self.device)
            r = int(out.numpy()[0])
            if r >= 0:
                return bool(r)
            self._grow_scratch(int(need.numpy().max()))

    def goal_points(self, slot: int, x, y, heading, v, step) -> np.ndarray:
        """(n,) bool: CommonRoad's goal test of states [m, m, rad, m/s] at absolute steps (broadcast)
        against ``slot``'s goal, in one launch."""
        wp, K = self._wp, self._K
        tab, slot = self._slot_tables(slot)
        x, y, heading, v, step = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (x, y, heading, v, step)))
        n = x.size
        if n == 0:
            return np.zeros(0, bool)
        pts = wp.array(np.stack([x.ravel(), y.ravel(), heading.ravel(), v.ravel()], 1), dtype=wp.vec4d,
                       device=self.device)
        steps = wp.array(step.ravel().astype(np.int32), dtype=int, device=self.device)
        out = wp.zeros(n, dtype=int, device=self.device)
        K.launch_goal_points(tab, int(slot), pts, steps, out, n, self.device)
        r = out.numpy()
        if (r < 0).any():  # as GoalArrays._angle_in
            raise AssertionError(ANGLE_INTERVAL_ERROR)
        return r == 1


class SlotChecks:
    """One episode's slot of a ``StepChecker``: what ``Episode`` calls."""

    def __init__(self, checker: StepChecker, slot: int):
        self.checker = checker
        self.slot = int(slot)

    def check(self, pose, step: int, row0) -> PoseCheck:
        return self.checker.check([self.slot], np.asarray(pose).reshape(1, 4), [step], np.asarray(row0).reshape(1, 2))[0]

    def off_road(self, x: float, y: float, heading: float, length: float, width: float) -> bool:
        return self.checker.off_road(self.slot, x, y, heading, length, width)

    def goal_points(self, x, y, heading, v, step) -> np.ndarray:
        return self.checker.goal_points(self.slot, x, y, heading, v, step)


def own_checks(scene, device="cpu", ego_length: float = EGO_LENGTH, ego_width: float = EGO_WIDTH) -> Optional[SlotChecks]:
    """A one-slot checker of ``scene`` on ``device`` (None: the scene has no tables)."""
    if not supports_tables(scene):
        return None
    ch = StepChecker(device, 1, ego_length, ego_width)
    ch.assign(0, scene)
    return SlotChecks(ch, 0)


__all__ = ["StepChecker", "SlotChecks", "PoseCheck", "scene_tables", "supports_tables", "own_checks"]
