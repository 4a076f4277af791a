"""Cascaded multirotor autopilot: velocity -> attitude -> body rates -> motor mix.

Pure Python and free of JSBSim, so it can be tested on its own; the simulator
(:mod:`services.sim.dynamics`) feeds it true states and writes its four
throttles into the F450 model.

Structure (rates are those the simulator runs it at by default)::

    velocity cmd (level-heading frame: fwd, left, up; yaw rate CCW)
      |  rotate by yaw into the world frame (x east, y north, z up)
      |  reference model: critically damped 2nd order (w_ref = 4 rad/s) with
      |  accel (3 m/s^2) and jerk (15 m/s^3) limits -> v_ref and feed-forward a_ref
      v
    [velocity PI, world frame, 100 Hz]  a = a_ref + kp_vel*(v_ref - v) + ki_vel*int(...)
      |  vertical accel clipped to [-accel_down_max, accel_up_max];
      |  horizontal accel clipped to (g + a_z) * tan(max_tilt)  -> tilt limit
      v
    thrust vector (heading frame) -> roll/pitch setpoints, collective thrust
      |  collective = m (g + a_z) / (cos roll cos pitch)  (measured tilt)
      v
    [attitude P, 100 Hz]  Euler-angle rates = k_att * error, yaw held on an
      |  integrated heading reference; converted to body rates p, q, r
      v
    [body-rate PID, 300 Hz (every physics step)]
      |  angular accel = kp*(w_sp - w) + ki*int(...) - kd*dw/dt   (per axis)
      |  torque = inertia * angular accel
      v
    [mixer]  per-motor thrust = T/4 -+ roll -+ pitch -+ yaw (yaw share capped)
      |  throttle = (thrust / thrust_max) ** (1 / thrust_exp)   (static curve)
      v
    four throttles in [0, 1]

Gain design. The F450 motor + 9.4 in propeller answer a throttle step with a
first-order thrust lag of about 65 ms (measured on the model with the airframe
held). The rate loop sees ``tau s^2 + (1 + kd) s + kp`` with that lag:
``kp = 40 /s, kd = 1.5`` give a natural frequency of about 25 rad/s with
damping 0.8 (measured: 63 % of a rate step in 63 ms, 2 % overshoot). The
attitude loop (6 /s: 90 % of a 20 deg step in 0.26 s, no overshoot) and the
velocity loop (2 /s) are each a factor of 3..4 slower than the loop they
drive, so the cascade separates. The reference model keeps a 2 m/s velocity
step to about 5 % overshoot (90 % in 0.85 s) and the tilt within a couple of
degrees of ``max_tilt`` under reversing commands. The derivative term uses
the true body angular acceleration the simulator reads from JSBSim (no
sensor noise is modelled), not a differenced gyro. The vertical integrator
may reach 4 m/s^2 because propeller thrust falls by a fifth in a 5 m/s climb
(advance ratio), which the static thrust curve does not know.

Motor order everywhere: front-right, aft-left, front-left, aft-right
(the F450 ``engine[0..3]`` order). FR and AL spin with ``sense = +1``;
raising them yaws the nose right.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

GRAVITY_MPS2 = 9.80665


def wrap_pi(angle_rad: float) -> float:
    """Angle wrapped into [-pi, pi), rad."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def _clip(value: float, limit: float) -> float:
    """``value`` clipped to [-limit, limit]."""
    return -limit if value < -limit else (limit if value > limit else value)


def _clip_norm(x: float, y: float, limit: float) -> tuple[float, float]:
    """2-D vector (x, y) scaled down to length ``limit`` if longer."""
    norm = math.hypot(x, y)
    if norm <= limit:
        return x, y
    return x * limit / norm, y * limit / norm


@dataclass(frozen=True)
class VehicleParams:
    """Physical constants of the multirotor the autopilot flies.

    Defaults are the F450 shipped with JSBSim (``aircraft/F450``); mass and
    inertia are overwritten from the loaded model by the simulator.
    """

    mass_kg: float = 1.4            # take-off mass, kg
    ixx_kgm2: float = 0.0190        # roll inertia, kg m^2
    iyy_kgm2: float = 0.0190        # pitch inertia, kg m^2
    izz_kgm2: float = 0.0252        # yaw inertia, kg m^2
    arm_m: float = 0.1651           # motor offset along body x and y (Propulsion.xml), m
    yaw_torque_m: float = 0.01965   # propeller reaction torque per newton of thrust, N m / N
    thrust_max_n: float = 15.64     # static thrust of one motor at throttle 1, sea level, N
    thrust_exp: float = 1.7         # static thrust ~ throttle ** thrust_exp (fit 0.2..0.7)

    def throttle_for(self, thrust_n: float) -> float:
        """Throttle in [0, 1] giving ``thrust_n`` (N) from one motor at rest in still air."""
        if thrust_n <= 0.0:
            return 0.0
        ratio = thrust_n / self.thrust_max_n
        return 1.0 if ratio >= 1.0 else ratio ** (1.0 / self.thrust_exp)


@dataclass(frozen=True)
class AutopilotGains:
    """Gains and limits of the cascade. Units per field; ranges are the sane ones."""

    # velocity loop (world frame)
    kp_vel_xy: float = 2.0          # horizontal velocity P, (m/s^2)/(m/s); 1..3
    ki_vel_xy: float = 0.5          # horizontal velocity I, (m/s^2)/m; 0..1.5
    kp_vel_z: float = 3.0           # vertical velocity P, (m/s^2)/(m/s); 1..5
    ki_vel_z: float = 1.0           # vertical velocity I, (m/s^2)/m; 0..3
    int_vel_xy_max_mps2: float = 2.0  # clamp on each horizontal velocity integrator, m/s^2; 0..4
    int_vel_z_max_mps2: float = 4.0   # clamp on the vertical one (propeller inflow), m/s^2; 0..6
    w_ref: float = 4.0              # bandwidth of the velocity reference model, rad/s; 2..8
    accel_ref_xy_mps2: float = 3.0  # accel limit of the horizontal velocity reference, m/s^2; 1..6
    accel_ref_z_mps2: float = 3.0   # accel limit of the vertical velocity reference, m/s^2; 1..6
    jerk_ref_xy_mps3: float = 15.0  # jerk limit of the horizontal velocity reference, m/s^3; 5..40
    jerk_ref_z_mps3: float = 15.0   # jerk limit of the vertical velocity reference, m/s^3; 5..40
    accel_xy_max_mps2: float = 5.0  # horizontal accel demand limit (tilt limits it too), m/s^2
    accel_up_max_mps2: float = 5.0  # upward accel demand limit, m/s^2; 2..10
    accel_down_max_mps2: float = 4.0  # downward accel demand limit (< g keeps thrust > 0), m/s^2
    max_speed_xy_mps: float = 12.0  # horizontal speed command clip, m/s
    max_climb_mps: float = 5.0      # climb command clip, m/s
    max_descent_mps: float = 8.0    # descent command clip (positive number), m/s
    # attitude loop
    k_att: float = 6.0              # roll/pitch angle P, (rad/s)/rad; 3..10
    k_yaw: float = 3.0              # heading P, (rad/s)/rad; 1..5
    max_yaw_rate: float = 1.5       # yaw-rate command clip, rad/s
    max_rate_rp: float = 3.0        # roll/pitch body-rate setpoint clip, rad/s
    max_rate_yaw: float = 2.0       # yaw body-rate setpoint clip, rad/s
    yaw_err_max: float = 0.5        # heading-reference lead over the heading, rad
    # body-rate loop (per physics step)
    kp_rate_rp: float = 40.0        # roll/pitch rate P, (rad/s^2)/(rad/s); 15..60
    ki_rate_rp: float = 15.0        # roll/pitch rate I, (rad/s^2)/rad; 0..40
    kd_rate_rp: float = 1.5         # roll/pitch rate D, (rad/s^2)/(rad/s^2); 0..2.5
    kp_rate_yaw: float = 6.0        # yaw rate P, (rad/s^2)/(rad/s); 2..10
    ki_rate_yaw: float = 2.0        # yaw rate I, (rad/s^2)/rad; 0..5
    int_rate_max: float = 5.0       # clamp on each rate integrator, rad/s^2
    yaw_share_max: float = 0.3      # yaw differential cap, fraction of per-motor collective


class Autopilot:
    """Velocity-command autopilot for a quad-X multirotor.

    Call :meth:`update_outer` at the outer rate (velocity + attitude loops) and
    :meth:`update_rate` at every physics step (rate loop + mixer).
    """

    def __init__(self, gains: AutopilotGains, vehicle: VehicleParams,
                 max_tilt_rad: float, outer_dt_s: float, inner_dt_s: float):
        self.g = gains
        self.v = vehicle
        self.tan_tilt = math.tan(max_tilt_rad)
        self.dt_out = outer_dt_s
        self.dt_in = inner_dt_s
        # Mixer constants, precomputed because update_rate runs every step.
        self._roll_k = vehicle.ixx_kgm2 / (4.0 * vehicle.arm_m)
        self._pitch_k = vehicle.iyy_kgm2 / (4.0 * vehicle.arm_m)
        self._yaw_k = vehicle.izz_kgm2 / (4.0 * vehicle.yaw_torque_m)
        self._inv_tmax = 1.0 / vehicle.thrust_max_n
        self._inv_exp = 1.0 / vehicle.thrust_exp
        self.reset(0.0)

    def reset(self, yaw_rad: float) -> None:
        """Clear all loop states; hover thrust; heading reference ``yaw_rad`` (world, CCW)."""
        self.vref = [0.0, 0.0, 0.0]      # shaped velocity reference, world, m/s
        self.aref = [0.0, 0.0, 0.0]      # its rate of change (feed-forward), world, m/s^2
        self.vint = [0.0, 0.0, 0.0]      # velocity integrators, m/s^2
        self.yaw_ref = yaw_rad           # heading reference, rad
        self.rate_sp = (0.0, 0.0, 0.0)   # body-rate setpoints p, q, r, rad/s
        self.rint = [0.0, 0.0, 0.0]      # rate integrators, rad/s^2
        self.thrust_n = self.v.mass_kg * GRAVITY_MPS2
        self.roll_sp = 0.0
        self.pitch_sp = 0.0

    def hover_throttle(self) -> float:
        """Throttle of each motor for hover in still air, [0, 1]."""
        return self.v.throttle_for(self.v.mass_kg * GRAVITY_MPS2 / 4.0)

    # -- outer loops -------------------------------------------------------

    def update_outer(self, cmd: tuple[float, float, float, float],
                     vel: tuple[float, float, float],
                     roll: float, pitch: float, yaw: float) -> None:
        """Velocity and attitude loops; sets rate setpoints and collective thrust.

        ``cmd`` = (fwd m/s, left m/s, up m/s, yaw rate rad/s CCW) in the level-heading
        frame; ``vel`` = world velocity (east, north, up) m/s; angles in rad
        (roll right-down +, pitch nose-up +, yaw CCW from east).
        """
        accel = self._velocity_loop(cmd, vel, yaw)
        self._attitude_setpoint(accel, roll, pitch, yaw)
        self._attitude_loop(cmd[3], roll, pitch, yaw)

    def _shape_reference(self, target: tuple[float, float, float]) -> tuple[float, float, float]:
        """Advance the velocity reference model toward ``target``; returns its accel, m/s^2.

        Critically damped second order (``w_ref``) with its acceleration and jerk
        clipped (horizontal ones as vectors, so the path stays straight): tilt
        then changes smoothly, feed-forward does not outrun the attitude loop and
        the vehicle neither overshoots nor over-tilts on a reversed command.
        """
        g, dt, ref, acc = self.g, self.dt_out, self.vref, self.aref
        w2, w2z = g.w_ref * g.w_ref, 2.0 * g.w_ref
        jx = w2 * (target[0] - ref[0]) - w2z * acc[0]
        jy = w2 * (target[1] - ref[1]) - w2z * acc[1]
        jz = _clip(w2 * (target[2] - ref[2]) - w2z * acc[2], g.jerk_ref_z_mps3)
        jx, jy = _clip_norm(jx, jy, g.jerk_ref_xy_mps3)
        ax, ay = _clip_norm(acc[0] + jx * dt, acc[1] + jy * dt, g.accel_ref_xy_mps2)
        az = _clip(acc[2] + jz * dt, g.accel_ref_z_mps2)
        acc[0], acc[1], acc[2] = ax, ay, az
        ref[0] += ax * dt
        ref[1] += ay * dt
        ref[2] += az * dt
        return ax, ay, az

    def _velocity_loop(self, cmd, vel, yaw) -> tuple[float, float, float]:
        """World-frame acceleration demand (east, north, up), m/s^2, within the tilt limit."""
        g = self.g
        fwd, left = cmd[0], cmd[1]
        fwd, left = _clip_norm(fwd, left, g.max_speed_xy_mps)
        up = min(max(cmd[2], -g.max_descent_mps), g.max_climb_mps)
        cy, sy = math.cos(yaw), math.sin(yaw)
        target = (cy * fwd - sy * left, sy * fwd + cy * left, up)
        ff = self._shape_reference(target)
        ref, vint, dt = self.vref, self.vint, self.dt_out
        err = (ref[0] - vel[0], ref[1] - vel[1], ref[2] - vel[2])

        az = ff[2] + g.kp_vel_z * err[2] + vint[2]
        az = min(max(az, -g.accel_down_max_mps2), g.accel_up_max_mps2)
        ax = ff[0] + g.kp_vel_xy * err[0] + vint[0]
        ay = ff[1] + g.kp_vel_xy * err[1] + vint[1]
        ah_max = min(g.accel_xy_max_mps2, (GRAVITY_MPS2 + az) * self.tan_tilt)
        saturated = math.hypot(ax, ay) > ah_max
        ax, ay = _clip_norm(ax, ay, ah_max)
        # Conditional integration: no horizontal wind-up while the tilt limit holds.
        if not saturated:
            vint[0] = _clip(vint[0] + g.ki_vel_xy * err[0] * dt, g.int_vel_xy_max_mps2)
            vint[1] = _clip(vint[1] + g.ki_vel_xy * err[1] * dt, g.int_vel_xy_max_mps2)
        vint[2] = _clip(vint[2] + g.ki_vel_z * err[2] * dt, g.int_vel_z_max_mps2)
        return ax, ay, az

    def _attitude_setpoint(self, accel, roll, pitch, yaw) -> None:
        """Roll/pitch setpoints (rad) and collective thrust (N) for a world accel demand."""
        cy, sy = math.cos(yaw), math.sin(yaw)
        a_fwd = cy * accel[0] + sy * accel[1]
        a_right = sy * accel[0] - cy * accel[1]
        a_lift = GRAVITY_MPS2 + accel[2]  # > 0: accel_down_max < g
        # Thrust direction in the heading frame (fwd, right, down) is
        # (-sin(pitch) cos(roll), sin(roll), -cos(pitch) cos(roll)).
        norm = math.sqrt(a_fwd * a_fwd + a_right * a_right + a_lift * a_lift)
        self.roll_sp = math.asin(a_right / norm)
        self.pitch_sp = math.atan2(-a_fwd, a_lift)
        # Tilt compensation on the measured attitude holds height while tilting.
        tilt_cos = max(math.cos(roll) * math.cos(pitch), 0.5)
        self.thrust_n = self.v.mass_kg * a_lift / tilt_cos

    def _attitude_loop(self, yaw_rate_cmd, roll, pitch, yaw) -> None:
        """Body-rate setpoints (rad/s) from attitude errors and the yaw-rate command."""
        g, dt = self.g, self.dt_out
        yaw_rate_cmd = _clip(yaw_rate_cmd, g.max_yaw_rate)
        self.yaw_ref += yaw_rate_cmd * dt
        yaw_err = _clip(wrap_pi(self.yaw_ref - yaw), g.yaw_err_max)
        self.yaw_ref = yaw + yaw_err  # keep the reference from running away when yaw saturates
        roll_dot = g.k_att * (self.roll_sp - roll)
        pitch_dot = g.k_att * (self.pitch_sp - pitch)
        psi_dot = -(yaw_rate_cmd + g.k_yaw * yaw_err)  # JSBSim heading rate is clockwise
        sr, cr = math.sin(roll), math.cos(roll)
        sp, cp = math.sin(pitch), math.cos(pitch)
        p = roll_dot - sp * psi_dot
        q = cr * pitch_dot + sr * cp * psi_dot
        r = -sr * pitch_dot + cr * cp * psi_dot
        self.rate_sp = (_clip(p, g.max_rate_rp), _clip(q, g.max_rate_rp), _clip(r, g.max_rate_yaw))

    # -- inner loop --------------------------------------------------------

    def update_rate(self, p: float, q: float, r: float,
                    pdot: float, qdot: float, rdot: float) -> tuple[float, float, float, float]:
        """Rate PID + mixer; body rates (rad/s) and their derivatives (rad/s^2) in.

        Returns throttles (FR, AL, FL, AR) in [0, 1].
        """
        g, rint, dt = self.g, self.rint, self.dt_in
        p_sp, q_sp, r_sp = self.rate_sp
        ep, eq, er = p_sp - p, q_sp - q, r_sp - r
        imax = g.int_rate_max
        rint[0] = _clip(rint[0] + g.ki_rate_rp * ep * dt, imax)
        rint[1] = _clip(rint[1] + g.ki_rate_rp * eq * dt, imax)
        rint[2] = _clip(rint[2] + g.ki_rate_yaw * er * dt, imax)
        alpha_p = g.kp_rate_rp * ep + rint[0] - g.kd_rate_rp * pdot
        alpha_q = g.kp_rate_rp * eq + rint[1] - g.kd_rate_rp * qdot
        alpha_r = g.kp_rate_yaw * er + rint[2]
        t0 = 0.25 * self.thrust_n
        dl = self._roll_k * alpha_p
        dm = self._pitch_k * alpha_q
        dn = _clip(self._yaw_k * alpha_r, g.yaw_share_max * t0)  # yaw yields to roll/pitch
        return (self._throttle(t0 - dl + dm + dn), self._throttle(t0 + dl - dm + dn),
                self._throttle(t0 + dl + dm - dn), self._throttle(t0 - dl - dm - dn))

    def _throttle(self, thrust_n: float) -> float:
        """Inverse static thrust curve, clipped to [0, 1]."""
        if thrust_n <= 0.0:
            return 0.0
        ratio = thrust_n * self._inv_tmax
        return 1.0 if ratio >= 1.0 else ratio ** self._inv_exp
