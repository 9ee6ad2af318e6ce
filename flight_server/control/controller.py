"""Model-based geometric controller (the fallback and the "prior controller" baseline).

The robot produces thrust along body z and torques about body x and y only, so the
controller steers the body z-axis (reduced attitude on S^2) and lets yaw float:

- Position loop (track): F_vec = F_ref b3_ref + m (kp e_p + kv e_v + integral) +
  c_tra (v - v_ref), where F_ref b3_ref = m (a_ref + g e_z) + c_tra v_ref is the reference's
  own force (the feedforward of the reference acceleration and drag). The desired body z is
  b3d = F_vec / |F_vec| (blended towards b3_ref when |F_vec| is small, e.g. inverted phases
  of a flip); the thrust is F = F_vec . b3 (Lee et al., 2010).
- Attitude (both modes): the error is the rotation taking b3 to b3d, angle in [0, pi] about
  an axis in the body xy-plane (at exactly 180 deg the axis follows the current rate, or body
  x); a cascade: rate command omega_cmd = omega_ff + sat(k_att angle axis), then
  tau = I (alpha_ff + k_rate (omega_cmd - omega)) + omega x I omega + c_rot omega |omega|
  on x and y. omega_ff and alpha_ff come from the reference body rates and torques, turned by
  the yaw difference between the body and the reference (the frame alignment of
  flight_server.alignment), because the reference's yaw and ours differ.
- Recovery (recover): b3d = e_z with no feedforward and no position control; thrust holds
  weight projected on the body z with vertical-velocity damping, fading to zero when the body
  points sideways or down. Handles 1000 deg/s tumbles and inverted starts.
- Output: projected onto the actuator polytope (robot_model.limits.input_polytope with
  margin * f_max) keeping the torque direction: the torque is scaled down only if no thrust
  could produce it, then the thrust is moved into the interval that produces that torque.

`RateDivider` runs the controller or policy at 1000/500/330/200/100/50 Hz inside 1 kHz ticks
with an integer phase accumulator (exact long-run rate, no drift); the caller holds the last
output between updates (zero-order hold).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from flight_server.control.alignment import yaw_cs
from flight_server.control.anchor import AnchorConfig
from flight_server.control.floor_tilt import FloorTiltConfig
from flight_server.control.monitor import TubeConfig
from flight_server.control.reference import ReferenceConfig
from protocol import CONFIG_DIR, ConfigError, Section, load_toml
from robot_model import RobotParams

DEFAULT_CONTROLLER_TOML = CONFIG_DIR / "controller.toml"


class StateLike(Protocol):
    """What the controller reads from an estimate: p, v (m, m/s, world), q [w, x, y, z]
    body-to-world, omega (rad/s, body)."""

    @property
    def p(self) -> np.ndarray: ...
    @property
    def v(self) -> np.ndarray: ...
    @property
    def q(self) -> np.ndarray: ...
    @property
    def omega(self) -> np.ndarray: ...


BANDWIDTH_SCALE_RANGE = (0.2, 2.0)
"""Allowed [geometric] bandwidth_scale."""
_BANDWIDTH_POWERS = {"k_att": 1, "k_rate": 1, "kv_xy": 1, "kv_z": 1, "kp_xy": 2, "kp_z": 2,
                     "ki_xy": 3, "ki_z": 3}
"""Gain -> the power of the bandwidth it scales with (rad/s per 1/s of the loop)."""


@dataclass(frozen=True)
class GeometricConfig:
    """Gains and limits (configs/controller.toml explains each value).

    Position: kp (1/s^2), kv (1/s), ki (1/s^3) per axis group xy / z; i_max (m/s^2) bounds
    the integral term; i_err_max (m) clips the position error fed to the integral (no
    wind-up on large steps); a_fb_max (m/s^2) bounds the feedback acceleration.
    Attitude: k_att (1/s, angle -> rate), k_rate (1/s, rate -> angular acceleration),
    rate_fb_max (rad/s) bounds the attitude feedback rate; f_small: fraction of m g below
    which b3d blends towards b3_ref.
    Recovery: k_vz (1/s) vertical-speed damping; upright_cos: below this body-z
    z-component the recovery thrust fades to zero; recovered_rate (rad/s, |omega_xy|) and
    recovered_tilt_deg (deg): when recovery is done.
    f_max_margin: fraction of each module's f_max the controller may command.
    The file's optional `bandwidth_scale` s (BANDWIDTH_SCALE_RANGE) scales every loop's
    bandwidth at load, keeping each loop's shape (its poles times s): k_att, k_rate, kv by s,
    kp by s^2, ki by s^3; bring-up gains for a rig whose loop is slower than nominal's
    (docs/bringup.md)."""

    kp_xy: float = 63.0
    kp_z: float = 80.5
    kv_xy: float = 13.3
    kv_z: float = 15.1
    ki_xy: float = 90.0
    ki_z: float = 122.5
    i_max: float = 3.0
    i_err_max: float = 0.005
    a_fb_max: float = 15.0
    k_att: float = 20.0
    k_rate: float = 70.0
    rate_fb_max: float = 25.0
    f_small: float = 0.2
    k_vz: float = 3.0
    upright_cos: float = 0.5
    recovered_rate: float = 1.0
    recovered_tilt_deg: float = 10.0
    f_max_margin: float = 0.95

    @staticmethod
    def from_section(sec: Section) -> GeometricConfig:
        keys = list(GeometricConfig.__dataclass_fields__)
        sec.unknown_keys([*keys, "bandwidth_scale"])
        vals = {}
        for k in keys:
            hi = 1.0 if k in ("upright_cos", "f_max_margin", "f_small") else 1e6
            if k == "recovered_tilt_deg":
                hi = 90.0
            vals[k] = sec.float(k, lo=0.0, lo_open=k in ("k_att", "k_rate", "f_max_margin",
                                                         "rate_fb_max"), hi=hi)
        lo_s, hi_s = BANDWIDTH_SCALE_RANGE
        bw = sec.float("bandwidth_scale", 1.0, lo=lo_s, hi=hi_s)
        for k, power in _BANDWIDTH_POWERS.items():
            vals[k] *= bw ** power
        cfg = GeometricConfig(**vals)
        if cfg.kv_xy * cfg.kp_xy <= cfg.ki_xy or cfg.kv_z * cfg.kp_z <= cfg.ki_z:
            raise ConfigError(f"{sec.where}: position PID unstable (need kv kp > ki per axis)")
        return cfg


@dataclass(frozen=True)
class ControllerFileConfig:
    """Everything in configs/controller.toml. feedback_rate_hz: policy/controller update
    rate inside the 1 kHz tick. torque_priority: see flight_server.amplitudes.
    force_compensation: show the policy the UKF's external-force estimate as a tilted gravity
    (flight_server.compensation), tilted at most compensation_max_tilt_deg (deg); with
    vertical_compensation also its vertical part as a thrust offset. thrust_gain_tau_s: time
    constant (s) of the in-flight thrust-gain estimate the policy's thrust is divided by
    (flight_server.control.thrust_gain), 0 for off.
    anchor: the takeoff anchoring of the policy's horizontal state (flight_server.anchor),
    None when off. floor_tilt: the policy's tilt limit near the floor
    (flight_server.control.floor_tilt), None when off."""

    geometric: GeometricConfig
    reference: ReferenceConfig
    tube: TubeConfig
    feedback_rate_hz: int = 1000
    torque_priority: bool = True
    force_compensation: bool = False
    compensation_max_tilt_deg: float = 35.0
    vertical_compensation: bool = False
    thrust_gain_tau_s: float = 0.0
    anchor: AnchorConfig | None = None
    floor_tilt: FloorTiltConfig | None = None


def load_controller_config(path: str | Path = DEFAULT_CONTROLLER_TOML) -> ControllerFileConfig:
    """Load configs/controller.toml into frozen dataclasses (errors name key and value)."""
    root = Section(load_toml(path), str(path))
    root.unknown_keys(["geometric", "reference", "tube", "feedback", "allocation", "anchor",
                      "floor_tilt"])
    fb = root.sub("feedback")
    fb.unknown_keys(["rate_hz", "force_compensation", "compensation_max_tilt_deg",
                     "vertical_compensation", "thrust_gain_tau_s"])
    al = root.sub("allocation")
    al.unknown_keys(["torque_priority"])
    tube = TubeConfig.from_section(root.sub("tube"))
    return ControllerFileConfig(
        geometric=GeometricConfig.from_section(root.sub("geometric")),
        reference=ReferenceConfig.from_section(root.sub("reference")),
        tube=tube,
        feedback_rate_hz=fb.int("rate_hz", lo=1, hi=1000),
        torque_priority=al.bool("torque_priority"),
        force_compensation=fb.bool("force_compensation", False),
        compensation_max_tilt_deg=fb.float("compensation_max_tilt_deg", 35.0, lo=1.0, hi=60.0),
        vertical_compensation=fb.bool("vertical_compensation", False),
        thrust_gain_tau_s=fb.float("thrust_gain_tau_s", 0.0, lo=0.0, hi=60.0),
        anchor=_anchor(root, tube.min_height),
        floor_tilt=_floor_tilt(root),
    )


def _anchor(root: Section, lift_height: float) -> AnchorConfig | None:
    """[anchor] (optional): enabled, blend_s, min_blend_s, max_wait_s; the robot counts as
    airborne from the tube's min_height_m, as for the tube's liftoff rule."""
    if not root.has("anchor"):
        return None
    sec = root.sub("anchor")
    sec.unknown_keys(["enabled", "blend_s", "min_blend_s", "max_wait_s"])
    if not sec.bool("enabled"):
        return None
    if lift_height <= 0.0:
        raise ConfigError(f"{sec.where}: the anchor needs [tube] min_height_m > 0 (the height "
                          f"from which the robot counts as airborne)")
    return AnchorConfig(lift_height=lift_height,
                        blend_s=sec.float("blend_s", lo=0.0, lo_open=True, hi=5.0),
                        min_blend_s=sec.float("min_blend_s", 0.2, lo=0.0, lo_open=True, hi=5.0),
                        max_wait_s=sec.float("max_wait_s", 0.3, lo=0.0, hi=5.0))


def _floor_tilt(root: Section) -> FloorTiltConfig | None:
    """[floor_tilt] (optional): enabled, max_tilt_deg, lookahead_s, delay_s, height_m."""
    if not root.has("floor_tilt"):
        return None
    sec = root.sub("floor_tilt")
    sec.unknown_keys(["enabled", "max_tilt_deg", "lookahead_s", "delay_s", "height_m"])
    if not sec.bool("enabled"):
        return None
    return FloorTiltConfig(
        max_tilt_deg=sec.float("max_tilt_deg", lo=0.0, lo_open=True, hi=89.0),
        lookahead_s=sec.float("lookahead_s", 0.02, lo=0.0, lo_open=True, hi=0.5),
        delay_s=sec.float("delay_s", 0.01, lo=0.0, hi=0.5),
        height_m=sec.float("height_m", 0.02, lo=0.0, lo_open=True, hi=0.5))


def _floats(a: np.ndarray | Sequence[float]) -> list[float]:
    """Plain floats of a vector (ndarray.tolist() is the fast path)."""
    return a.tolist() if isinstance(a, np.ndarray) else [float(v) for v in a]


def project_to_polytope(u: np.ndarray, arm_x: float, arm_y: float,
                        f_max: np.ndarray | Sequence[float]) -> bool:
    """Move u = [F, tau_x, tau_y] (in place) into {0 <= M u <= f_max}; True if it changed.

    The torque keeps its direction and is scaled only as far as needed for some thrust to
    produce it; the thrust is then clipped into the interval that produces that torque.
    """
    f_in, tx, ty = u.tolist()
    ux = 0.25 * tx / arm_x
    uy = 0.25 * ty / arm_y
    d = (-ux - uy, ux - uy, ux + uy, -ux + uy)
    fm = f_max.tolist() if isinstance(f_max, np.ndarray) else tuple(f_max)
    scale = 1.0
    for j in range(4):
        for i in range(4):
            gap = d[j] - d[i]
            if gap > 0.0 and gap * scale > fm[j]:
                scale = fm[j] / gap
    changed = scale < 1.0
    if changed:
        u[1] = tx * scale
        u[2] = ty * scale
    lo = max(0.0, -scale * min(d))
    hi = min(fm[k] - scale * d[k] for k in range(4))
    f4 = 0.25 * f_in
    if f4 < lo:
        u[0] = 4.0 * lo
        changed = True
    elif f4 > hi:
        u[0] = 4.0 * max(hi, lo)
        changed = True
    return changed


class GeometricController:
    """Reduced-attitude geometric controller. State: the position integral (reset()).

    f_max (4,) N: the calibration's per-module peak lift (ActuatorBank.f_max).
    After each call: `saturated` (the output was moved onto the polytope), `tilt` (rad, angle
    between body z and the desired body z), `b3d` (3,) desired body z in the world.
    """

    def __init__(self, cfg: GeometricConfig, robot: RobotParams, f_max: np.ndarray) -> None:
        self.cfg = cfg
        self.robot = robot
        self.f_lim = np.asarray(f_max, dtype=float).reshape(4) * cfg.f_max_margin
        self._f_lim = tuple(self.f_lim.tolist())
        self._arm_x, self._arm_y = float(robot.arm_x), float(robot.arm_y)
        self._ixx, self._iyy, self._izz = (float(i) for i in robot.inertia)
        self._m = float(robot.mass)
        self._g = float(robot.gravity)
        self._ctra = float(robot.drag_translational)
        self._crot = float(robot.drag_rotational)
        self._i = [0.0, 0.0, 0.0]   # position integral (m/s^2)
        self.b3d = np.array([0.0, 0.0, 1.0])
        self.tilt = 0.0
        self.saturated = False
        self._cos_rec = math.cos(math.radians(cfg.recovered_tilt_deg))

    def reset(self) -> None:
        """Clear the position integral (on every mode change)."""
        self._i[:] = (0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ attitude
    def _torque(self, q: Sequence[float], omega: Sequence[float],
                b3d: tuple[float, float, float], wff: tuple[float, float],
                aff: tuple[float, float]) -> tuple[float, float]:
        """Body torques (tau_x, tau_y) for q (4 floats), omega (3 floats)."""
        w, x, y, z = q
        # b3d in body coordinates: R^T b3d
        X, Y, Z = b3d
        bx = (1 - 2 * (y * y + z * z)) * X + 2 * (x * y + w * z) * Y + 2 * (x * z - w * y) * Z
        by = 2 * (x * y - w * z) * X + (1 - 2 * (x * x + z * z)) * Y + 2 * (y * z + w * x) * Z
        bz = 2 * (x * z + w * y) * X + 2 * (y * z - w * x) * Y + (1 - 2 * (x * x + y * y)) * Z
        wx, wy, wz = omega
        sxy = math.hypot(bx, by)
        angle = math.atan2(sxy, bz)
        self.tilt = angle
        if sxy > 1e-9:
            ax, ay = -by / sxy, bx / sxy  # e_z x b3d_body, normalised
        elif bz < 0.0:
            n = math.hypot(wx, wy)
            ax, ay = (wx / n, wy / n) if n > 0.5 else (1.0, 0.0)
        else:
            ax, ay = 0.0, 0.0
        cfg = self.cfg
        r = min(cfg.k_att * angle, cfg.rate_fb_max)
        cx = wff[0] + r * ax
        cy = wff[1] + r * ay
        ixx, iyy, izz = self._ixx, self._iyy, self._izz
        c = self._crot
        tx = (ixx * (aff[0] + cfg.k_rate * (cx - wx)) + (izz - iyy) * wy * wz
              + c * wx * abs(wx))
        ty = (iyy * (aff[1] + cfg.k_rate * (cy - wy)) + (ixx - izz) * wz * wx
              + c * wy * abs(wy))
        return tx, ty

    def _finish(self, f: float, tx: float, ty: float) -> np.ndarray:
        u = np.array((f, tx, ty))
        self.saturated = project_to_polytope(u, self._arm_x, self._arm_y, self._f_lim)
        return u

    # ------------------------------------------------------------------ modes
    def recover(self, est: StateLike, dt: float) -> np.ndarray:
        """Damp rotation and restore upright, no position control: u (3,)."""
        q = _floats(est.q)
        x, y = q[1], q[2]
        b3z = 1.0 - 2.0 * (x * x + y * y)
        self.b3d[:] = (0.0, 0.0, 1.0)
        tx, ty = self._torque(q, _floats(est.omega), (0.0, 0.0, 1.0), (0.0, 0.0), (0.0, 0.0))
        cfg = self.cfg
        f_up = self._m * (self._g - cfg.k_vz * float(est.v[2]))
        w0 = cfg.upright_cos
        if b3z >= w0:
            f = f_up / b3z
        else:
            f = f_up / w0 * max(b3z, 0.0) / w0
        return self._finish(max(f, 0.0), tx, ty)

    def is_recovered(self, est: StateLike) -> bool:
        """|omega_xy| below recovered_rate and tilt below recovered_tilt_deg (yaw rate is not
        controllable and is ignored)."""
        q = est.q
        x, y = float(q[1]), float(q[2])
        b3z = 1.0 - 2.0 * (x * x + y * y)
        om = est.omega
        return (math.hypot(float(om[0]), float(om[1])) < self.cfg.recovered_rate
                and b3z > self._cos_rec)

    def track(self, est: StateLike, x_ref: np.ndarray, u_ref: np.ndarray,
              dt: float) -> np.ndarray:
        """Follow x_ref (13,) with feedforward u_ref (3,); dt (s) since the last call
        (integrator). Hover, takeoff and landing are tracks of their references."""
        cfg = self.cfg
        m = self._m
        xr = _floats(x_ref)
        p, v, q = _floats(est.p), _floats(est.v), _floats(est.q)
        ep = (xr[0] - p[0], xr[1] - p[1], xr[2] - p[2])
        ev = (xr[3] - v[0], xr[4] - v[1], xr[5] - v[2])
        ig = self._i
        lim = cfg.i_err_max  # conditional integration: big steps do not wind it up
        i0 = ig[0] + cfg.ki_xy * min(max(ep[0], -lim), lim) * dt
        i1 = ig[1] + cfg.ki_xy * min(max(ep[1], -lim), lim) * dt
        i2 = ig[2] + cfg.ki_z * min(max(ep[2], -lim), lim) * dt
        n_i = math.sqrt(i0 * i0 + i1 * i1 + i2 * i2)
        if n_i > cfg.i_max:
            k_i = cfg.i_max / n_i
            i0, i1, i2 = i0 * k_i, i1 * k_i, i2 * k_i
        ig[0], ig[1], ig[2] = i0, i1, i2
        ax = cfg.kp_xy * ep[0] + cfg.kv_xy * ev[0] + i0
        ay = cfg.kp_xy * ep[1] + cfg.kv_xy * ev[1] + i1
        az = cfg.kp_z * ep[2] + cfg.kv_z * ev[2] + i2
        na = math.sqrt(ax * ax + ay * ay + az * az)
        if na > cfg.a_fb_max:
            k = cfg.a_fb_max / na
            ax, ay, az = ax * k, ay * k, az * k
        # reference attitude: body z (for the force) and body x (for the yaw alignment)
        rw, rx, ry, rz = xr[6:10]
        b3r = (2 * (rx * rz + rw * ry), 2 * (ry * rz - rw * rx), 1 - 2 * (rx * rx + ry * ry))
        r1r = (1 - 2 * (ry * ry + rz * rz), 2 * (rx * ry + rw * rz), 2 * (rx * rz - rw * ry))
        f_ref, t_ref_x, t_ref_y = _floats(u_ref)
        c = self._ctra
        fx = f_ref * b3r[0] + m * ax - c * ev[0]
        fy = f_ref * b3r[1] + m * ay - c * ev[1]
        fz = f_ref * b3r[2] + m * az - c * ev[2]
        nf = math.sqrt(fx * fx + fy * fy + fz * fz)
        small = cfg.f_small * m * self._g
        if nf >= small and nf > 0.0:
            b3d = (fx / nf, fy / nf, fz / nf)
        else:
            gx, gy, gz = fx + (small - nf) * b3r[0], fy + (small - nf) * b3r[1], \
                fz + (small - nf) * b3r[2]
            ng = math.sqrt(gx * gx + gy * gy + gz * gz)
            b3d = (gx / ng, gy / ng, gz / ng) if ng > 1e-12 else b3r
        self.b3d[:] = b3d
        # feedforward body rates / accelerations of the reference, turned into our yaw
        cs, sn = yaw_cs(q, r1r)
        wrx, wry, wrz = xr[10:13]
        ixx, iyy, izz = self._ixx, self._iyy, self._izz
        cr = self._crot
        arx = (t_ref_x - (izz - iyy) * wry * wrz - cr * wrx * abs(wrx)) / ixx
        ary = (t_ref_y - (ixx - izz) * wrz * wrx - cr * wry * abs(wry)) / iyy
        wff = (cs * wrx - sn * wry, sn * wrx + cs * wry)
        aff = (cs * arx - sn * ary, sn * arx + cs * ary)
        tx, ty = self._torque(q, _floats(est.omega), b3d, wff, aff)
        w, x, y, z = q
        b3 = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
        f = fx * b3[0] + fy * b3[1] + fz * b3[2]
        return self._finish(max(f, 0.0), tx, ty)


class RateDivider:
    """Decides on which base ticks (base_hz, e.g. the 1 kHz tick) the controller updates so
    that it runs at rate_hz on average with no drift: an integer phase accumulator gains
    rate_hz per tick and fires when it reaches base_hz (330 Hz: exactly 330 updates in every
    1000 ticks, intervals of 3 or 4 ticks). The first tick after reset() always fires."""

    def __init__(self, rate_hz: int, base_hz: int = 1000) -> None:
        if not (isinstance(rate_hz, int) and isinstance(base_hz, int)):
            raise ConfigError(f"rates must be integers (Hz), got {rate_hz!r}, {base_hz!r}")
        if not 1 <= rate_hz <= base_hz:
            raise ConfigError(f"feedback rate {rate_hz} Hz must be in [1, {base_hz}] Hz")
        self.rate_hz = rate_hz
        self.base_hz = base_hz
        self.reset()

    def reset(self) -> None:
        self._acc = self.base_hz - self.rate_hz
        self.updates = 0
        self.ticks = 0

    def tick(self) -> bool:
        """Advance one base tick; True when the controller should update on this tick."""
        self.ticks += 1
        self._acc += self.rate_hz
        if self._acc >= self.base_hz:
            self._acc -= self.base_hz
            self.updates += 1
            return True
        return False
