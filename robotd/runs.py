"""One run's arrays (a simulated campaign run or a recorded trial) and their .npz files.

A `RunRecord` is what campaigns write, what `robotd analyze` reads, and what a recorded
MCAP trial is converted into; all arrays are over ``steps`` control periods in the wheel
order of ``config["geometry"]["wheels"]``. It is the batch form of the messages:
`from_messages` builds one from ``robotd.wheels/1`` and ``robotd.estimate/1`` messages.
"""

from __future__ import annotations

import dataclasses
import json
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from robotd.errors import InputError

if TYPE_CHECKING:
    from robotd.messages import Estimate, Wheels

FORMAT = "robotd.run/2"
#: Older formats this module still reads. In ``robotd.run/1`` ``truth`` was the body
#: velocity at the end of each period; it is read into ``truth_end`` and ``truth``.
READS = (FORMAT, "robotd.run/1")


@dataclass
class EstimateArrays:
    """One filter's outputs over a run: posterior mean [vx, vy, wz], covariance, NIS, log-lik."""

    mean: np.ndarray  # (steps, 3)
    cov: np.ndarray  # (steps, 3, 3)
    nis: np.ndarray  # (steps,)
    loglik: np.ndarray  # (steps,)


@dataclass
class RunRecord:
    """Arrays of one run; `truth`/`pose` exist only for simulated runs."""

    t_s: np.ndarray  # (steps,) seconds since the run started
    dt_s: np.ndarray  # (steps,) measured period
    speeds: np.ndarray  # (steps, n) rad/s
    counts: np.ndarray  # (steps, n) cumulative counts
    setpoint: np.ndarray  # (steps, n) rad/s
    duty: np.ndarray  # (steps, n) in [-1, 1]
    raw: np.ndarray  # (steps, 3) eq. 16, "no filter"
    estimates: dict[str, EstimateArrays] = field(default_factory=dict)
    #: (steps, 3) true [vx, vy, wz], body frame, averaged over each period (what a wheel
    #: speed from counts measures); the truth every figure and statistic compares with
    truth: np.ndarray | None = None
    #: (steps, 3) true [vx, vy, wz] at the end of each period (the older "truth")
    truth_end: np.ndarray | None = None
    pose: np.ndarray | None = None  # (steps, 3) true [x, y, theta], world frame
    #: simulator truth per step: `robotd.sim.physics.WHEEL_TRUTH` names (steps, n) and
    #: ``kick`` (steps,); see `robotd.sim.physics.PeriodTruth` for units
    sim_truth: dict[str, np.ndarray] = field(default_factory=dict)
    #: slip monitor per step, [left, right]: magnitudes (m/s) and flags (bool)
    slip: np.ndarray | None = None
    slip_flags: np.ndarray | None = None
    #: (steps,) yaw rate read from the gyro each period (rad/s), when the run had one
    gyro: np.ndarray | None = None
    config: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def wheels(self) -> list[str]:
        return list(self.config.get("geometry", {}).get("wheels", ["FL", "FR", "RR", "RL"]))


def from_messages(
    wheels: Sequence[Wheels],
    estimates: Mapping[str, Mapping[int, Estimate]],
    *,
    config: Mapping[str, Any] | None = None,
    meta: Mapping[str, Any] | None = None,
) -> RunRecord:
    """The arrays of a run from its messages: one row per wheels sample, in order.

    ``estimates``: per filter kind, its messages by ``seq``; a sample without one gets NaN.
    ``raw`` and the slip monitor's ``slip`` / ``slip_flags`` come from the first kind's
    messages (None when they carry none). ``gyro`` is the wheels samples' ``yaw_rate``
    (NaN where a read failed) when they say a gyro is fitted. ``t_s`` counts from the
    first ``stamp``.
    """
    steps = len(wheels)
    raw = np.full((steps, 3), np.nan)
    slip = np.full((steps, 2), np.nan)
    slip_flags = np.zeros((steps, 2), dtype=bool)
    has_slip = False
    out: dict[str, EstimateArrays] = {}
    for j, (kind, by_seq) in enumerate(estimates.items()):
        e = EstimateArrays(
            mean=np.full((steps, 3), np.nan),
            cov=np.full((steps, 3, 3), np.nan),
            nis=np.full(steps, np.nan),
            loglik=np.full(steps, np.nan),
        )
        for i, w in enumerate(wheels):
            m = by_seq.get(w.seq)
            if m is None:
                continue
            e.mean[i], e.cov[i] = m.mean, m.cov
            e.nis[i] = np.nan if m.nis is None else m.nis
            e.loglik[i] = np.nan if m.loglik is None else m.loglik
            if j == 0:
                raw[i] = m.raw
                if m.slip is not None and m.slip_flags is not None:
                    has_slip = True
                    slip[i] = [np.nan if x is None else x for x in m.slip]
                    slip_flags[i] = m.slip_flags
        out[kind] = e
    start = wheels[0].stamp if wheels else 0.0
    gyro = None
    if any(w.gyro for w in wheels):
        gyro = np.array([np.nan if w.yaw_rate is None else w.yaw_rate for w in wheels], float)
    return RunRecord(
        t_s=np.array([w.stamp - start for w in wheels], dtype=float),
        dt_s=np.array([w.dt for w in wheels], dtype=float),
        speeds=np.array([w.speed for w in wheels], dtype=float).reshape(steps, -1),
        counts=np.array([w.counts for w in wheels], dtype=float).reshape(steps, -1),
        setpoint=np.array([w.setpoint for w in wheels], dtype=float).reshape(steps, -1),
        duty=np.array([w.duty for w in wheels], dtype=float).reshape(steps, -1),
        raw=raw,
        estimates=out,
        slip=slip if has_slip else None,
        slip_flags=slip_flags if has_slip else None,
        gyro=gyro,
        config=dict(config or {}),
        meta=dict(meta or {}),
    )


_ARRAYS = ("t_s", "dt_s", "speeds", "counts", "setpoint", "duty", "raw")


def applied_duty(run: RunRecord) -> list[np.ndarray | None]:
    """Per step the duty applied during its period: the one recorded after the previous
    sample (a wheels message carries the duty set after its sample); None for the first
    step, and for every step when the duty's shape is not the speeds'."""
    duty = np.asarray(run.duty, dtype=float)
    if duty.shape != np.shape(run.speeds):
        return [None] * run.steps
    return [None, *duty[:-1]]


def complete_steps(run: RunRecord) -> RunRecord:
    """`run` without the steps that lack a finite estimate of some recorded kind.

    A truncated recording can keep a wheels sample whose estimates were cut off; its NaN
    covariance would stop the analysis (eigenvalues of NaN). Returns `run` itself when
    every step is complete; otherwise a copy of the complete steps, with
    ``meta["incomplete_dropped"]`` counting the steps left out.
    """
    if not run.estimates:
        return run
    ok = np.ones(run.steps, dtype=bool)
    for e in run.estimates.values():
        ok &= np.isfinite(np.asarray(e.cov, dtype=float)).all(axis=(1, 2))
        ok &= np.isfinite(np.asarray(e.mean, dtype=float)).all(axis=1)
    if ok.all():
        return run

    n = run.steps

    def take(a: Any) -> Any:
        """Rows `ok` of a per-step array (or of each in a dict); anything else as it is."""
        if isinstance(a, EstimateArrays):
            return EstimateArrays(*(take(getattr(a, f.name)) for f in dataclasses.fields(a)))
        if isinstance(a, dict):
            return {k: take(v) for k, v in a.items()}
        if isinstance(a, np.ndarray) and a.ndim >= 1 and a.shape[0] == n:
            return a[ok]
        return a

    meta = {**run.meta, "incomplete_dropped": int((~ok).sum())}
    seqs = meta.get("seqs")
    if isinstance(seqs, list) and len(seqs) == n:
        meta["seqs"] = [q for q, keep in zip(seqs, ok, strict=True) if keep]
    fields = {
        f.name: take(getattr(run, f.name))
        for f in dataclasses.fields(run)
        if f.name not in ("config", "meta")
    }
    return dataclasses.replace(run, **fields, meta=meta)


def save_npz(run: RunRecord, path: str | Path) -> Path:
    """Write `run` to one compressed .npz (arrays plus JSON config/meta)."""
    p = Path(path)
    data: dict[str, Any] = {k: getattr(run, k) for k in _ARRAYS}
    for kind, est in run.estimates.items():
        for part in ("mean", "cov", "nis", "loglik"):
            data[f"est.{kind}.{part}"] = getattr(est, part)
    for name in ("truth", "truth_end", "pose", "slip", "slip_flags", "gyro"):
        a = getattr(run, name)
        if a is not None:
            data[name] = a
    for name, a in run.sim_truth.items():
        data[f"sim.{name}"] = a
    header = {"format": FORMAT, "config": run.config, "meta": run.meta}
    data["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    tmp = p.with_name(p.name + ".part")
    with tmp.open("wb") as fh:
        np.savez_compressed(fh, **data)
    tmp.replace(p)
    return p


def load_npz(path: str | Path) -> RunRecord:
    """Read a file written by `save_npz`; InputError names what is wrong otherwise."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            files = set(z.files)
            if "header" not in files:
                raise InputError(f"{p}: not a robotd run file (no header)")
            header = json.loads(bytes(z["header"]).decode())
            if not isinstance(header, dict):
                raise InputError(f"{p}: not a robotd run file (its header is not a JSON object)")
            if header.get("format") not in READS:
                raise InputError(f"{p}: unsupported run format {header.get('format')!r}")
            arrays = {k: z[k] for k in _ARRAYS}
            kinds = sorted({f.split(".")[1] for f in files if f.startswith("est.")})
            estimates = {
                k: EstimateArrays(
                    *(z[f"est.{k}.{part}"] for part in ("mean", "cov", "nis", "loglik"))
                )
                for k in kinds
            }
            opt = {
                k: (z[k] if k in files else None)
                for k in ("truth", "truth_end", "pose", "slip", "slip_flags", "gyro")
            }
            if header.get("format") == "robotd.run/1" and opt["truth"] is not None:
                opt["truth_end"] = opt["truth"]
            sim_truth = {f[4:]: z[f] for f in files if f.startswith("sim.")}
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except (zipfile.BadZipFile, ValueError, KeyError, OSError, EOFError) as e:
        raise InputError(f"{p}: not a readable robotd run file ({e})") from None
    run = RunRecord(
        **arrays,
        estimates=estimates,
        **opt,  # type: ignore[arg-type]
        sim_truth=sim_truth,
        config=header.get("config") or {},
        meta=header.get("meta") or {},
    )
    if not isinstance(run.config, dict) or not isinstance(run.meta, dict):
        raise InputError(f"{p}: not a robotd run file (config/meta in its header are not objects)")
    _check_shapes(run, p)
    return run


def _check_shapes(run: RunRecord, p: Path) -> None:
    """InputError naming the first array whose shape does not fit ``steps`` and the wheels."""
    if run.t_s.ndim != 1:
        raise InputError(f"{p}: array t_s has shape {run.t_s.shape}, expected (steps,)")
    steps, n = run.steps, len(run.wheels)
    want: dict[str, tuple[np.ndarray | None, tuple[int, ...]]] = {
        "t_s": (run.t_s, (steps,)),
        "dt_s": (run.dt_s, (steps,)),
        "speeds": (run.speeds, (steps, n)),
        "counts": (run.counts, (steps, n)),
        "setpoint": (run.setpoint, (steps, n)),
        "duty": (run.duty, (steps, n)),
        "raw": (run.raw, (steps, 3)),
        "truth": (run.truth, (steps, 3)),
        "truth_end": (run.truth_end, (steps, 3)),
        "pose": (run.pose, (steps, 3)),
        "slip": (run.slip, (steps, 2)),
        "slip_flags": (run.slip_flags, (steps, 2)),
        "gyro": (run.gyro, (steps,)),
    }
    for name, arr in run.sim_truth.items():
        want[f"sim.{name}"] = (arr, (steps,) if name == "kick" else (steps, n))
    for kind, est in run.estimates.items():
        want[f"est.{kind}.mean"] = (est.mean, (steps, 3))
        want[f"est.{kind}.cov"] = (est.cov, (steps, 3, 3))
        want[f"est.{kind}.nis"] = (est.nis, (steps,))
        want[f"est.{kind}.loglik"] = (est.loglik, (steps,))
    for name, (a, shape) in want.items():
        if a is not None and a.shape != shape:
            raise InputError(
                f"{p}: array {name} has shape {a.shape}, expected {shape} "
                f"({steps} steps, {n} wheels)"
            )
