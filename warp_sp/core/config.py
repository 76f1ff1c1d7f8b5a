"""``--config FILE.toml``: cost weights, vehicle limits, evaluator settings and the sampling box,
read into the frozen dataclasses of ``warp_sp.core.params`` and written back into every manifest.

A file sets any subset of the defaults::

    [weights]              # CostWeights (Eq. 7): w_v, w_a, w_j, w_d, w_dist, w_t, w_lc
    w_d = 50.0

    [vehicle]              # VehicleParams: length, width [m], v_max [m/s], a_max [m/s^2],
    a_max = 8.0            #   kappa_max [1/m], n_discs

    [evaluator]            # EvalConfig: max_horizon [s], check_curvature, min_speed_for_dprime [m/s]
    check_curvature = true #   (dt is the closed loop's 0.1 s and cannot be changed here)

    [sampling]             # the end-state box of the grid samplers (FOP, FISS+, SP's fallback):
    d_range = [-2.0, 2.0]  #   d_f [m], s_d_f [m/s], T [s]; the CVAE keeps its checkpoint's box
    v_range = [0.0, 14.0]
    t_range = [3.0, 5.0]

Unknown sections or keys, wrong types and invalid values are a ``ConfigError`` naming the file
and the key.  ``config_to_dict`` gives the same shape back (every value, defaults included),
and ``config_from_dict`` reads it, so a manifest's ``"config"`` reproduces the run.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from .params import COST_PRESETS, DEFAULT_COST, SAMPLING_BOX, CostWeights, EvalConfig, SamplingGrid, VehicleParams


class ConfigError(ValueError):
    """A configuration file or dict that cannot be used; the message names the file and key."""


_EVAL_KEYS = ("max_horizon", "check_curvature", "min_speed_for_dprime")
_BOX_KEYS = ("d_range", "v_range", "t_range")


@dataclass(frozen=True)
class RunConfig:
    """Everything a run takes from a config file.  ``box`` is a 1 x 1 x 1 ``SamplingGrid``
    whose ranges are the sampling box (as ``params.SAMPLING_BOX``)."""

    evaluator: EvalConfig = field(default_factory=lambda: EvalConfig(weights=COST_PRESETS[DEFAULT_COST]))
    box: SamplingGrid = SAMPLING_BOX
    source: Optional[str] = None  # the file it came from (None: the defaults)

    def __post_init__(self) -> None:
        if not isinstance(self.evaluator, EvalConfig):
            raise ConfigError(f"RunConfig.evaluator must be an EvalConfig, got {type(self.evaluator).__name__}")
        if not isinstance(self.box, SamplingGrid):
            raise ConfigError(f"RunConfig.box must be a SamplingGrid, got {type(self.box).__name__}")
        if self.box.t_range[1] > self.evaluator.max_horizon + 1e-9:
            raise ConfigError(f"{self.source or 'config'}: [sampling] t_range upper end {self.box.t_range[1]} s "
                              f"exceeds [evaluator] max_horizon {self.evaluator.max_horizon} s")

    @property
    def weights(self) -> CostWeights:
        return self.evaluator.weights

    @property
    def vehicle(self) -> VehicleParams:
        return self.evaluator.vehicle


def _fields(cls) -> list:
    return [f.name for f in dataclasses.fields(cls)]


def _section(d: dict, name: str, known, where: str) -> dict:
    sec = d.get(name, {})
    if not isinstance(sec, dict):
        raise ConfigError(f"{where}: [{name}] must be a table, got {type(sec).__name__}")
    for k in sec:
        if k not in known:
            raise ConfigError(f"{where}: [{name}] unknown key {k!r} (known: {', '.join(known)})")
    return sec


def _number(where: str, sec: str, key: str, v, kind=float):
    if kind is bool:
        if not isinstance(v, bool):
            raise ConfigError(f"{where}: [{sec}] {key} must be true or false, got {v!r}")
        return v
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{where}: [{sec}] {key} must be a number, got {v!r}")
    if kind is int:
        if isinstance(v, float) and not v.is_integer():
            raise ConfigError(f"{where}: [{sec}] {key} must be an integer, got {v!r}")
        return int(v)
    return float(v)


def _preset(cost: str) -> CostWeights:
    if cost not in COST_PRESETS:
        raise ConfigError(f"--cost: unknown cost preset {cost!r} (known: {', '.join(COST_PRESETS)})")
    return COST_PRESETS[cost]


def config_from_dict(d: dict, source: Optional[str] = None, cost: str = DEFAULT_COST) -> RunConfig:
    """A ``RunConfig`` from the TOML-shaped dict (sections weights, vehicle, evaluator, sampling);
    [weights] keys override the cost preset ``cost`` (``params.COST_PRESETS``)."""
    base = _preset(cost)
    where = source or "config"
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected a table of sections, got {type(d).__name__}")
    d = {k: v for k, v in d.items() if k != "source"}
    for k in d:
        if k not in ("weights", "vehicle", "evaluator", "sampling"):
            raise ConfigError(f"{where}: unknown section [{k}] (known: weights, vehicle, evaluator, sampling)")
    w = _section(d, "weights", _fields(CostWeights), where)
    veh = _section(d, "vehicle", _fields(VehicleParams), where)
    ev = _section(d, "evaluator", _EVAL_KEYS, where)
    box = _section(d, "sampling", _BOX_KEYS, where)
    try:
        weights = dataclasses.replace(base, **{k: _number(where, "weights", k, v) for k, v in w.items()})
        vehicle = VehicleParams(**{k: _number(where, "vehicle", k, v, int if k == "n_discs" else float)
                                   for k, v in veh.items()})
        ev_kw = {k: _number(where, "evaluator", k, v, bool if k == "check_curvature" else float) for k, v in ev.items()}
        evaluator = EvalConfig(vehicle=vehicle, weights=weights, **ev_kw)
        box_kw = {}
        for k, v in box.items():
            if not (isinstance(v, (list, tuple)) and len(v) == 2):
                raise ConfigError(f"{where}: [sampling] {k} must be [lo, hi], got {v!r}")
            box_kw[k] = tuple(_number(where, "sampling", k, x) for x in v)
        grid = dataclasses.replace(SAMPLING_BOX, **box_kw)
    except ConfigError:
        raise
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{where}: {e}") from None
    return RunConfig(evaluator=evaluator, box=grid, source=source)


def load_config(path, cost: str = DEFAULT_COST) -> RunConfig:
    """Read a TOML file into a ``RunConfig``; ``None`` gives the defaults.  cost: the preset of the
    cost weights (``params.COST_PRESETS``: "ours", the default, or "paper") that the file's
    [weights] keys override."""
    if path is None:
        return RunConfig(evaluator=EvalConfig(weights=_preset(cost)))
    path = os.fspath(path)
    try:
        import tomllib
    except ImportError:  # Python 3.10
        try:
            import tomli as tomllib
        except ImportError:
            raise ConfigError(f"--config {path}: reading TOML needs Python >= 3.11 or the tomli package") from None
    if not os.path.isfile(path):
        raise ConfigError(f"--config: no such file: {path}")
    try:
        with open(path, "rb") as f:
            d = tomllib.load(f)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"--config {path}: not valid TOML ({e})") from None
    return config_from_dict(d, source=str(path), cost=cost)


def config_to_dict(cfg: RunConfig) -> dict:
    """Every value of ``cfg`` in the file's shape (what manifests record)."""
    ev = cfg.evaluator
    return {
        "source": cfg.source,
        "weights": dataclasses.asdict(ev.weights),
        "vehicle": dataclasses.asdict(ev.vehicle),
        "evaluator": {k: getattr(ev, k) for k in _EVAL_KEYS},
        "sampling": {k: list(getattr(cfg.box, k)) for k in _BOX_KEYS},
    }


def config_to_toml(cfg: RunConfig) -> str:
    """The TOML text of ``config_to_dict`` (without the source)."""
    lines = []
    for sec, vals in config_to_dict(cfg).items():
        if sec == "source":
            continue
        lines.append(f"[{sec}]")
        for k, v in vals.items():
            if isinstance(v, bool):
                s = "true" if v else "false"
            elif isinstance(v, (list, tuple)):
                s = "[" + ", ".join(repr(float(x)) for x in v) + "]"
            else:
                s = repr(v)
            lines.append(f"{k} = {s}")
        lines.append("")
    return "\n".join(lines)


def grid_for(n: int, box: Optional[SamplingGrid] = None) -> SamplingGrid:
    """The grid of N = n samples (``SamplingGrid.for_n``) over ``box``'s ranges (default box if None)."""
    g = SamplingGrid.for_n(n)
    if box is None:
        return g
    return dataclasses.replace(g, d_range=tuple(box.d_range), v_range=tuple(box.v_range), t_range=tuple(box.t_range))


__all__ = ["ConfigError", "RunConfig", "config_from_dict", "load_config", "config_to_dict", "config_to_toml",
           "grid_for"]
