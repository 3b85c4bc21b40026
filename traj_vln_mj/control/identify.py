"""``python -m traj_vln_mj.control.identify LOGS --out profile.toml``: fit a response profile.

Fits the :class:`~traj_vln_mj.control.response.ResponseProfile` of a robot (the locomotion
controller's latency, dead bands, gait-start hold, tracking gains, time constants, acceleration
limits and pelvis sway) from logged commands and odometry with timestamps. LOGS are run folders
(or their ``episode.json``, or folders holding run folders): ``twists`` (t, vx, vy, wz: every
command sent, base frame) and ``odometry`` (t, x, y, yaw), as ``run``, ``eval`` and ``deploy``
write them; an optional ``body`` series (t, pelvis_roll, pelvis_pitch, radians) fits the sway.

Method (output error, the :class:`~traj_vln_mj.control.response.ResponseModel` itself as the
model): the logged commands are replayed through the model (each valid ``command_duration_s``
of the base profile, as the SDK base sends them) and the model's base-frame displacement over
every odometry interval is compared with the logged one (:func:`velocity_residuals`). Continuous
parameters (``tracking.*``) are fitted by least squares; the latency and the start hold by a
coarse-to-fine grid; the dead bands by the command magnitudes in the logs (midway between the
largest command that moved nothing and the smallest that moved the robot). The sway is a sinusoid
fitted to the pelvis attitude while the model says the robot steps. Step responses (a standing
robot, a constant command, a stop: :func:`record_step_log` records them from any plant) identify
everything; what a log cannot show (no command near the dead band, no stop) stays at the base
profile's value, which the written comment says. Odometry drift is not identifiable from
odometry alone and is kept.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, NamedTuple

import numpy as np
import tyro

from traj_vln_mj import cli
from traj_vln_mj.atomic import atomic_write_text
from traj_vln_mj.control.base import Plant
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.odometry import relative_pose2d
from traj_vln_mj.control.response import (
    ResponseModel,
    ResponseProfile,
    integrate_pose2d,
    load_response_profile,
    profile_to_toml,
)
from traj_vln_mj.errors import ConfigError

#: Metres of residual per radian of yaw residual (weights the yaw rate against linear speeds).
YAW_WEIGHT = 0.3

#: Parameters :func:`fit_profile` fits by least squares (section, key, lower, upper bound).
CONTINUOUS = (
    ("tracking", "gain_vx", 0.0, 2.0),
    ("tracking", "gain_vy", 0.0, 2.0),
    ("tracking", "gain_wz", 0.0, 2.0),
    ("tracking", "tau_rise_s", 0.02, 3.0),
    ("tracking", "tau_stop_s", 0.02, 3.0),
    ("tracking", "accel_linear", 0.1, 20.0),
    ("tracking", "accel_yaw", 0.1, 40.0),
)
#: Acceleration limits start low (m/s^2, rad/s^2), where they bind: an inactive limit has no
#: gradient, and least squares raises a binding one until it fits (or stops binding).
ACCELERATIONS = (("tracking", "accel_linear"), ("tracking", "accel_yaw"))
ACCEL_STARTS = (0.3, 0.5)
#: Largest latency (s) the fit considers.
MAX_LATENCY = 1.0
#: Largest dead band (m/s or rad/s) the fit considers.
MAX_DEAD_BAND = 0.4
DEAD_BANDS = (("command", "dead_band_linear"), ("command", "dead_band_yaw"))
SWAY = ("sway",)
ALL_GROUPS = ("command", "tracking", "sway")


_STAND = (Twist(), 2.0)

#: The standard step-response experiment (one log per entry: (twist, seconds) steps from a
#: standing start, each step followed by standing); what the shipped tracking and sway were
#: fitted from on the physics plant (:func:`record_step_log`).
STEP_SCHEDULE = (
    (_STAND, (Twist(0.3), 5.0), _STAND, (Twist(0.5), 5.0), (Twist(0.25), 3.0), _STAND),
    (_STAND, (Twist(0.0, 0.25), 4.0), _STAND, (Twist(0.0, 0.0, 0.5), 4.0), _STAND),
    (_STAND, (Twist(0.4, 0.0, 0.3), 5.0), _STAND, (Twist(0.2), 4.0), _STAND),
)


class ResponseLog(NamedTuple):
    """One log: (N, 4) twists (t, vx, vy, wz), (M, 4) odometry (t, x, y, yaw), optional (K, 3)
    body (t, pelvis_roll, pelvis_pitch); ``source`` names the file."""

    twists: np.ndarray
    odometry: np.ndarray
    body: np.ndarray | None
    source: str


class FitResult(NamedTuple):
    """The fitted profile, the residual RMS (m/s) before and after, and per-field notes."""

    profile: ResponseProfile
    rms_before: float
    rms_after: float
    notes: dict[str, str]


# -- logs ----------------------------------------------------------------------------------------


def _series(payload: dict, key: str, columns: Sequence[str], source: str) -> np.ndarray | None:
    entry = payload.get(key)
    if entry is None:
        return None
    values = entry.get("values") if isinstance(entry, dict) else entry
    cols = entry.get("columns") if isinstance(entry, dict) else None
    if cols is not None and list(cols[: len(columns)]) != list(columns):
        raise ConfigError(f"{source}: {key} columns are {cols}, expected {list(columns)}")
    try:
        arr = np.asarray(values, dtype=np.float64).reshape(-1, len(columns))
    except (TypeError, ValueError):
        raise ConfigError(
            f"{source}: {key} must be rows of {len(columns)} numbers ({', '.join(columns)})"
        ) from None
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{source}: {key} holds non-finite values")
    if len(arr) > 1 and np.any(np.diff(arr[:, 0]) < 0):
        raise ConfigError(f"{source}: {key} timestamps go backwards")
    return arr


def load_log(path: str | Path) -> ResponseLog:
    """Read one ``episode.json`` (or the run folder holding it) into a :class:`ResponseLog`."""
    path = Path(path)
    file = path / "episode.json" if path.is_dir() else path
    try:
        payload = json.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"log {file} does not exist") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"log {file} is not JSON: {exc}") from None
    if not isinstance(payload, dict):
        raise ConfigError(f"log {file} is not an episode.json object")
    twists = _series(payload, "twists", ("t", "vx", "vy", "wz"), str(file))
    odometry = _series(payload, "odometry", ("t", "x", "y", "yaw"), str(file))
    if twists is None or odometry is None or len(twists) < 2 or len(odometry) < 3:
        raise ConfigError(
            f"log {file} has no timed twists and odometry (episode.json fields 'twists' and "
            "'odometry', written by run / eval --save-runs / deploy)"
        )
    body = _series(payload, "body", ("t", "pelvis_roll", "pelvis_pitch"), str(file))
    return ResponseLog(twists, odometry, body, str(file))


def find_logs(paths: Iterable[str | Path]) -> list[Path]:
    """``episode.json`` files of the given files, run folders or folders of run folders."""
    found: list[Path] = []
    for p in map(Path, paths):
        if p.is_file():
            found.append(p)
        elif (p / "episode.json").is_file():
            found.append(p / "episode.json")
        elif p.is_dir():
            found += sorted(p.rglob("episode.json"))
        else:
            raise ConfigError(f"log {p} does not exist (give run folders or episode.json files)")
    if not found:
        raise ConfigError(f"no episode.json under {', '.join(map(str, paths))}")
    return found


def record_step_log(
    plant: Plant,
    schedule: Sequence[tuple[Twist, float]],
    *,
    dt: float = 0.1,
    start: np.ndarray | None = None,
    attitude: Callable[[], tuple[float, float]] | None = None,
) -> dict:
    """Drive ``plant`` (any :class:`~traj_vln_mj.control.base.Plant`) through ``schedule``
    ((twist, seconds) steps, the twist re-sent every ``dt``) from a standing start; returns an
    ``episode.json``-shaped dict with ``twists``, ``odometry`` and ``body``: the attitude (roll,
    pitch) that ``attitude()`` gives, default the body state's pelvis (a physics plant passes
    its torso's: the cameras ride on the torso, and the response plant sways its torso through
    the pelvis, the waist fixed)."""
    plant.reset(np.zeros(3) if start is None else np.asarray(start, dtype=np.float64))
    twists: list[list[float]] = []
    odom: list[list[float]] = []
    body: list[list[float]] = []

    def sample() -> None:
        t = float(plant.time)
        odom.append([t, *map(float, plant.odometry())])
        if attitude is None:
            b = plant.body_state()
            roll, pitch = b.pelvis_roll, b.pelvis_pitch
        else:
            roll, pitch = attitude()
        body.append([t, float(roll), float(pitch)])

    sample()
    for twist, seconds in schedule:
        for _ in range(max(1, round(seconds / dt))):
            twists.append([float(plant.time), twist.vx, twist.vy, twist.wz])
            plant.apply(twist, dt)
            sample()
    return {
        "twists": {"columns": ["t", "vx", "vy", "wz"], "values": twists},
        "odometry": {"columns": ["t", "x", "y", "yaw"], "values": odom},
        "body": {"columns": ["t", "pelvis_roll", "pelvis_pitch"], "values": body},
    }


def log_from_dict(payload: dict, source: str = "log") -> ResponseLog:
    """A :class:`ResponseLog` from an ``episode.json``-shaped dict (:func:`record_step_log`)."""
    twists = _series(payload, "twists", ("t", "vx", "vy", "wz"), source)
    odometry = _series(payload, "odometry", ("t", "x", "y", "yaw"), source)
    if twists is None or odometry is None:
        raise ConfigError(f"{source}: no 'twists' and 'odometry' series")
    body = _series(payload, "body", ("t", "pelvis_roll", "pelvis_pitch"), source)
    return ResponseLog(twists, odometry, body, source)


# -- the model on a log --------------------------------------------------------------------------


def replay(
    profile: ResponseProfile,
    log: ResponseLog,
    *,
    on_sample: Callable[[int, ResponseModel], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Replay ``log``'s commands through the model; (M - 1, 3) predicted and measured base-frame
    mean velocities (vx, vy, wz) over each odometry interval, and the interval lengths (s).

    ``on_sample(k, model)`` is called at every odometry sample ``k`` (after the model reached it).
    """
    model = ResponseModel(profile)
    duration = profile.command.command_duration_s
    t0 = min(float(log.twists[0, 0]), float(log.odometry[0, 0]))
    odo = log.odometry
    cmds = log.twists
    j = 0
    pred = np.zeros((len(odo) - 1, 3))
    rows: list[np.ndarray] = []

    def run_to(t: float) -> None:
        gap = t - t0 - model.time
        if gap > 1e-9:
            rows.append(model.advance(gap))

    for k in range(len(odo)):
        t = float(odo[k, 0])
        while j < len(cmds) and cmds[j, 0] <= t + 1e-9:
            run_to(float(cmds[j, 0]))
            model.command(tuple(cmds[j, 1:4]), duration)
            j += 1
        run_to(t)
        if k > 0:
            dt = t - float(odo[k - 1, 0])
            if rows and dt > 0:
                end = integrate_pose2d(np.zeros(3), np.concatenate(rows))
                pred[k - 1] = end / dt
        rows.clear()
        if on_sample is not None:
            on_sample(k, model)
    dts = np.diff(odo[:, 0])
    meas = np.zeros_like(pred)
    for k in range(len(odo) - 1):
        if dts[k] > 0:
            meas[k] = relative_pose2d(odo[k, 1:4], odo[k + 1, 1:4]) / dts[k]
    return pred, meas, dts


def velocity_residuals(profile: ResponseProfile, logs: Sequence[ResponseLog]) -> np.ndarray:
    """Predicted minus measured mean velocities of every odometry interval of every log,
    weighted by the interval's length; yaw rate scaled by :data:`YAW_WEIGHT` (m/rad)."""
    out = []
    for log in logs:
        pred, meas, dts = replay(profile, log)
        w = np.sqrt(np.clip(dts, 0.0, None) / max(float(np.mean(dts)), 1e-9))[:, None]
        r = (pred - meas) * w
        r[:, 2] *= YAW_WEIGHT
        out.append(r.ravel())
    return np.concatenate(out)


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r * r))) if r.size else 0.0


def _set(profile: ResponseProfile, section: str, key: str, value: float) -> ResponseProfile:
    sub = dataclasses.replace(getattr(profile, section), **{key: float(value)})
    return dataclasses.replace(profile, **{section: sub})


def _get(profile: ResponseProfile, section: str, key: str) -> float:
    return float(getattr(getattr(profile, section), key))


# -- fitting -------------------------------------------------------------------------------------


def _fit_continuous(
    profile: ResponseProfile,
    logs: Sequence[ResponseLog],
    names: Collection[str],
    max_nfev: int = 200,
) -> ResponseProfile:
    """Levenberg-Marquardt on the logarithms of the named ``tracking`` parameters (all
    positive), clipped to their bounds; a result worse than the start is discarded."""
    from scipy.optimize import least_squares

    params = [c for c in CONTINUOUS if f"{c[0]}.{c[1]}" in names]
    if not params:
        return profile
    lo = np.array([max(p[2], 1e-3) for p in params])
    hi = np.array([p[3] for p in params])
    x0 = np.log(np.clip([_get(profile, s, k) for s, k, _, _ in params], lo, hi))

    def make(x: np.ndarray) -> ResponseProfile:
        p = profile
        for (s, k, _, _), v in zip(params, np.clip(np.exp(x), lo, hi), strict=True):
            p = _set(p, s, k, v)
        return p

    start = velocity_residuals(profile, logs)
    sol = least_squares(
        lambda x: velocity_residuals(make(x), logs),
        x0,
        method="lm",
        diff_step=1e-3,
        xtol=1e-8,
        ftol=1e-10,
        max_nfev=max_nfev,
    )
    fitted = make(sol.x)
    return fitted if _rms(velocity_residuals(fitted, logs)) <= _rms(start) else profile


def _fit_grid(
    profile: ResponseProfile,
    logs: Sequence[ResponseLog],
    section: str,
    key: str,
    values: Iterable[float],
    refit: Collection[str] = frozenset(),
    max_nfev: int = 20,
) -> ResponseProfile:
    """Best value of ``section.key`` among ``values``; at each the ``refit`` parameters are
    refitted by least squares (a delay trades against the time constants)."""
    best, best_cost = profile, _rms(velocity_residuals(profile, logs))
    for v in values:
        trial = _set(profile, section, key, round(float(v), 3))
        if refit:
            trial = _fit_continuous(trial, logs, refit, max_nfev)
        cost = _rms(velocity_residuals(trial, logs))
        if cost < best_cost - 1e-12:
            best, best_cost = trial, cost
    return best


def _around(value: float, half: float, step: float, upper: float) -> np.ndarray:
    return np.arange(max(0.0, value - half), min(upper, value + half) + 1e-9, step)


def _command_magnitudes(logs: Sequence[ResponseLog], key: str) -> np.ndarray:
    values = []
    for log in logs:
        c = log.twists[:, 1:4]
        values.append(np.hypot(c[:, 0], c[:, 1]) if key == "dead_band_linear" else np.abs(c[:, 2]))
    mags = np.unique(np.round(np.concatenate(values), 4))
    return mags[mags > 1e-4]


def _fit_dead_band(
    profile: ResponseProfile, logs: Sequence[ResponseLog], key: str
) -> tuple[ResponseProfile, str | None]:
    """Midway between command magnitudes, the best cut; None note when the logs cannot tell."""
    mags = _command_magnitudes(logs, key)
    if len(mags) == 0:
        return profile, None
    small = mags[mags <= MAX_DEAD_BAND]
    if len(small) > 40:  # the follower's continuous slow-downs: cuts on quantiles
        small = np.unique(np.quantile(small, np.linspace(0, 1, 40)))
        mags = np.concatenate([small, mags[mags > MAX_DEAD_BAND][:1]])
    cuts = np.concatenate([[0.0], (mags[:-1] + mags[1:]) / 2, [mags[-1] + 1e-3]])
    cuts = cuts[cuts <= MAX_DEAD_BAND]
    costs = [_rms(velocity_residuals(_set(profile, "command", key, c), logs)) for c in cuts]
    best = float(np.min(costs))
    good = [c for c, cost in zip(cuts, costs, strict=True) if cost <= best * (1 + 1e-6) + 1e-12]
    # the best cuts form an interval between two logged magnitudes: take its middle
    value = 0.5 * (min(good) + max(good))
    if len(good) == len(cuts):
        return profile, None
    return _set(profile, "command", key, round(value, 4)), f"{min(good):.3f}-{max(good):.3f}"


def _sinusoid(t: np.ndarray, y: np.ndarray, freqs: np.ndarray) -> list[tuple[float, float, float]]:
    """Least squares ``a sin(wt) + b cos(wt) + c + d t`` per frequency: (explained variance of
    the sinusoid, amplitude, phase)."""
    out = []
    for f in freqs:
        w = 2 * math.pi * f
        ramp = t - t.mean()  # a slow lean change is not sway
        a_mat = np.stack([np.sin(w * t), np.cos(w * t), np.ones_like(t), ramp], axis=1)
        coef, *_ = np.linalg.lstsq(a_mat, y, rcond=None)
        fit = a_mat[:, :2] @ coef[:2]
        out.append((float(np.var(fit)), math.hypot(coef[0], coef[1]), math.atan2(coef[1], coef[0])))
    return out


def fit_sway(profile: ResponseProfile, logs: Sequence[ResponseLog]) -> tuple[ResponseProfile, str]:
    """Roll and pitch sinusoids over the stepping segments (model walking with its envelope at
    90 %, at least 2 s long); frequencies on a 0.02 Hz grid from 0.5 to 4 Hz."""
    segments = []  # (gait time, roll, pitch) arrays per stepping segment
    for log in logs:
        if log.body is None:
            continue
        gait = np.full(len(log.odometry), np.nan)

        def mark(k: int, model: ResponseModel, gait: np.ndarray = gait) -> None:
            if model.walking and model._envelope > 0.9:
                gait[k] = model._gait_t

        replay(profile, log, on_sample=mark)
        body_t = log.body[:, 0]
        roll = np.interp(log.odometry[:, 0], body_t, log.body[:, 1])
        pitch = np.interp(log.odometry[:, 0], body_t, log.body[:, 2])
        ok = np.isfinite(gait)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if b - a >= 3 and gait[b - 1] - gait[a] >= 2.0:
                segments.append((gait[a:b], roll[a:b], pitch[a:b]))
    if not segments:
        return profile, "no body series with stepping of 2 s or more: sway kept"
    freqs = np.arange(0.5, 4.0 + 1e-9, 0.02)
    fitted = {}
    for name, col in (("roll", 1), ("pitch", 2)):
        power = np.zeros(len(freqs))
        per_seg = []
        for seg in segments:
            res = _sinusoid(seg[0], seg[col], freqs)
            power += np.array([r[0] for r in res]) * len(seg[0])
            per_seg.append(res)
        i = int(np.argmax(power))
        amps = [res[i][1] for res in per_seg]
        phases = [res[i][2] for res in per_seg]
        fitted[name] = (float(freqs[i]), float(np.mean(amps)), phases)
    fr, ar, phr = fitted["roll"]
    fp, ap, php = fitted["pitch"]
    rel = [p - (fp / fr) * r for p, r in zip(php, phr, strict=True)]
    phase = math.degrees(math.atan2(np.mean(np.sin(rel)), np.mean(np.cos(rel))))
    sway = dataclasses.replace(
        profile.sway,
        roll_amplitude_deg=round(math.degrees(ar), 3),
        roll_frequency_hz=round(fr, 3),
        pitch_amplitude_deg=round(math.degrees(ap), 3),
        pitch_frequency_hz=round(fp, 3),
        pitch_phase_deg=round(phase, 1),
    )
    return dataclasses.replace(profile, sway=sway), f"{len(segments)} stepping segments"


def parse_fit(spec: str) -> set[str]:
    """``--fit`` value: comma-separated groups (command, tracking, sway) or section.key names."""
    names: set[str] = set()
    known = {f"{s}.{k}" for s, k, *_ in CONTINUOUS} | {"command.latency_s", "command.start_hold_s"}
    known |= {f"{s}.{k}" for s, k in DEAD_BANDS}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        if item in ALL_GROUPS:
            names |= {n for n in known if n.startswith(item + ".")} | ({"sway"} & {item})
        elif item in known:
            names.add(item)
        else:
            valid = ", ".join([*ALL_GROUPS, *sorted(known)])
            raise ConfigError(f"--fit {item!r} is not a fitted parameter; valid: {valid}")
    return names


def fit_profile(
    logs: Sequence[ResponseLog],
    base: ResponseProfile | None = None,
    *,
    fit: set[str] | None = None,
    rounds: int = 2,
) -> FitResult:
    """Fit the parameters named in ``fit`` (default all) to ``logs``, starting from ``base``."""
    profile = base or load_response_profile()
    names = parse_fit(",".join(ALL_GROUPS)) if fit is None else set(fit)
    rms_before = _rms(velocity_residuals(profile, logs))
    notes: dict[str, str] = {}
    for (section, key), low in zip(ACCELERATIONS, ACCEL_STARTS, strict=True):
        if f"{section}.{key}" in names:  # an inactive limit has no gradient: start it active
            profile = _set(profile, section, key, low)
    for section, key in DEAD_BANDS:  # whether the robot moves at all: tracking-independent
        if f"{section}.{key}" in names:
            profile, bracket = _fit_dead_band(profile, logs, key)
            if bracket is not None:
                notes[f"{section}.{key}"] = f"identify: best cut {bracket}"
    continuous = {n for n in names if n.startswith("tracking.")}
    taus = continuous & {"tracking.tau_rise_s", "tracking.tau_stop_s"}
    fit_latency, fit_hold = "command.latency_s" in names, "command.start_hold_s" in names
    profile = _fit_continuous(profile, logs, continuous, 100)
    for _ in range(rounds):
        if fit_hold:
            # the onset from standing (latency + start hold) is sharp whatever the tracking
            lat = profile.command.latency_s
            onset = lat + profile.command.start_hold_s
            for half, step in ((1.0, 0.05), (0.05, max(0.01, profile.substep_s))):
                values = [o - lat for o in _around(onset, half, step, 2.0) if o >= lat]
                profile = _fit_grid(profile, logs, "command", "start_hold_s", values)
                onset = lat + profile.command.start_hold_s
            notes["command.start_hold_s"] = "identify: grid fit of the onset"
        if fit_latency:
            # the latency alone delays every later change; it trades against the time
            # constants, refitted at each value (keeping the onset where the hold is fitted)
            onset = profile.command.latency_s + profile.command.start_hold_s
            fine = max(0.01, profile.substep_s)
            for half, step in ((MAX_LATENCY, 0.1), (0.06, fine)):
                best, best_cost = profile, _rms(velocity_residuals(profile, logs))
                for lat in _around(profile.command.latency_s, half, step, MAX_LATENCY):
                    trial = _set(profile, "command", "latency_s", round(float(lat), 3))
                    if fit_hold:
                        if lat > onset + 1e-9:
                            continue
                        trial = _set(trial, "command", "start_hold_s", round(onset - lat, 3))
                    trial = _fit_continuous(trial, logs, taus, 15)
                    cost = _rms(velocity_residuals(trial, logs))
                    if cost < best_cost - 1e-12:
                        best, best_cost = trial, cost
                profile = best
            notes["command.latency_s"] = "identify: grid fit"
        profile = _fit_continuous(profile, logs, continuous)
    for section, key, lo, hi in CONTINUOUS:
        if f"{section}.{key}" in names:
            value = _get(profile, section, key)
            at_bound = min(abs(value - lo), abs(value - hi)) <= 1e-6 * max(1.0, hi)
            notes[f"{section}.{key}"] = (
                f"identify: at the fit's bound [{lo}, {hi}]: not identified by these logs"
                if at_bound
                else "identify: least squares"
            )
    for section, key in DEAD_BANDS:
        if f"{section}.{key}" in names and f"{section}.{key}" not in notes:
            notes[f"{section}.{key}"] = "identify: the logs cannot tell (kept)"
    if "sway" in names:
        profile, how = fit_sway(profile, logs)
        for f in dataclasses.fields(profile.sway):
            if f.name != "envelope_tau_s":
                notes[f"sway.{f.name}"] = f"identify: {how}"
    rms_after = _rms(velocity_residuals(profile, logs))
    return FitResult(profile, rms_before, rms_after, notes)


# -- command line --------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class IdentifyArgs:
    """Fit a response profile (assets/g1/response.toml format) from run folders' episode.json
    (timed twists and odometry)."""

    logs: Annotated[tuple[str, ...], tyro.conf.Positional, cli.one_or_more("LOGS")]
    """Run folders, episode.json files or their parents."""
    out: Path
    """Profile TOML to write."""
    base: Path | None = None
    """Start profile (default shipped)."""
    fit: str = ",".join(ALL_GROUPS)
    """What to fit: groups command, tracking, sway or section.key names (comma-separated)."""


def main(argv: list[str] | None = None) -> int:
    """Entry point: fit and write the profile; exit 0, or 2 with one line on bad input."""
    return cli.run(
        IdentifyArgs,
        execute,
        argv,
        prog="python -m traj_vln_mj.control.identify",
        signals=cli.Signals.RAISE,
        description=IdentifyArgs.__doc__,
    )


def execute(args: IdentifyArgs) -> int:
    """Fit the profile the arguments describe and write it (atomically); print the residuals."""
    base = load_response_profile(args.base)
    names = parse_fit(args.fit)
    paths = find_logs(args.logs)
    logs = [load_log(p) for p in paths]
    result = fit_profile(logs, base, fit=names)
    source = args.base or "the shipped profile"
    comments = {
        f"{s}.{f.name}": f"kept from {source}"
        for s in ("command", "tracking", "sway", "odometry")
        for f in dataclasses.fields(getattr(result.profile, s))
    }
    comments.update(result.notes)
    header = (
        f"# Response profile fitted by traj_vln_mj.control.identify from {len(logs)} log(s):\n"
        + "".join(f"#   {p}\n" for p in paths[:20])
        + f"# velocity residual RMS {result.rms_before:.4f} -> {result.rms_after:.4f} m/s\n"
    )
    atomic_write_text(args.out, header + profile_to_toml(result.profile, comments))
    print(f"logs: {len(logs)}")
    print(f"rms_before_m_per_s: {result.rms_before:.4f}")
    print(f"rms_after_m_per_s: {result.rms_after:.4f}")
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
