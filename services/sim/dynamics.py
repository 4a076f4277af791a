"""Multirotor flight dynamics for the simulator: JSBSim's F450 quad flown by our autopilot.

Physics is JSBSim 1.3 running the ``F450`` quadcopter that ships inside the
``jsbsim`` package (loaded from ``jsbsim.get_default_root_dir()``, never
copied). Its four brushless motors (``DJI_E305``) and 9.4 in propellers
(``DJI_9450``) are driven through the model's own external-command inputs
``fcs/cmd{FR,AL,FL,AR}_ext_nd`` (throttle 0..1); the F450's built-in
rate-SCAS stays disengaged (``fcs/ScasEngage = 0``) and the cascaded
autopilot of :mod:`services.sim.autopilot` closes every loop in Python.

Loop rates (defaults): physics and body-rate loop at ``physics_hz`` = 300 Hz,
velocity + attitude loops and the terrain update at ``outer_hz`` = 100 Hz.
See the autopilot module docstring for the cascade, gains and their design.

Frames and units (all SI):

| quantity  | convention                                                      |
|-----------|-----------------------------------------------------------------|
| x, y, z   | world, m: x east, y north, z up; flat earth about a reference  |
|           | lat/lon (``DynamicsConfig.ref_lat_deg/ref_lon_deg``), z = 0 at |
|           | sea level = the ground plane                                    |
| vx, vy, vz| world ground velocity, m/s (vz up positive)                     |
| roll      | rad, right wing down positive                                   |
| pitch     | rad, nose up positive                                           |
| yaw       | rad in [-pi, pi), 0 facing +x (east), CCW positive              |
|           | (JSBSim heading psi is north = 0, clockwise: yaw = pi/2 - psi)  |
| agl       | m, height of the vehicle reference point (CG) above the surface |
|           | under it; the gear touches at ``agl`` ~ ``GEAR_HEIGHT_M``       |

Commands to :meth:`Dynamics.step` are in the level-heading frame: vx forward,
vy left, vz up (m/s), the body FLU frame rotated by yaw only, and yaw_rate
(rad/s, CCW positive).

Episode end: the first gear contact with the surface (JSBSim ``gear/wow``, or
the surface rising above the gear between terrain updates, e.g. a roof edge)
ends integration. It is a ``"crash"`` if the vertical speed exceeds
``crash_speed_mps``, the tilt exceeds ``crash_tilt_deg``, or the gear is
buried deeper than ``edge_strike_m`` (flew into a roof edge); otherwise a
``"touchdown"``.

Wind is JSBSim's steady wind (``atmosphere/wind-{north,east}-fps``);
turbulence is JSBSim's Tustin-discretised MIL-F-8785C (Dryden) model
(``atmosphere/turb-type = 4``). Below 1000 ft it is set by the "wind speed at
20 ft" W20 alone, with vertical intensity sigma_w = 0.1 W20, so
``gust_mps`` = sigma_w and W20 = 10 gust_mps; the horizontal intensity is
larger, sigma_u = sigma_w / (0.177 + 0.000823 h_ft) ** 0.4 (about 1.4 sigma_w
at 100 m, 1.8 sigma_w at 15 m). Turbulence draws from a generator seeded by
``atmosphere/randomseed`` = ``seed``, so runs repeat bitwise. The field is
frozen in the air mass and swept past the vehicle at its airspeed, so it
vanishes for a vehicle hovering in still air (JSBSim skips it at zero
airspeed): turbulence needs wind or motion.

The F450's aerodynamics are a plain drag (CD = 1 on 0.016 m^2) with no
moments, so wind and turbulence act on it through drag and propeller inflow
only: a 10 m/s wind costs about 1 N of drag (a 4 deg lean).

Terrain: ``ground_height_fn`` is called at ``outer_hz`` (and by
:meth:`Dynamics.state`), and JSBSim's ``position/terrain-elevation-asl-ft``
is set to its value when it changes, so the gear meets the roof under the
vehicle. At 100 Hz a vehicle at 2 m/s moves 2 cm between updates; calling a
Python callable at every 300 Hz step would cost more than the physics.

Speed: one ``FGFDMExec.run()`` of the F450 costs about 6 us, the Python rate
loop and mixer about 3 us, the outer loops (every third step) about 5 us: a
real-time factor of about 340x at 300 Hz on one core (``python -m bench.physics``).
JSBSim output goes to ``logging`` (logger ``sim.jsbsim``), not stdout.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable

import jsbsim

from common.geometry import tilt_rad
from services.sim.autopilot import Autopilot, AutopilotGains, VehicleParams, wrap_pi

log = logging.getLogger("sim.dynamics")
jsbsim_log = logging.getLogger("sim.jsbsim")

FT_M = 0.3048                  # metres per foot
SLUG_KG = 14.5939029           # kilograms per slug
SLUGFT2_KGM2 = 1.35581795      # kg m^2 per slug ft^2
GEAR_HEIGHT_M = 0.1524         # F450 contact points below the CG (Gear.xml), m
MODEL = "F450"
MOTORS = ("FR", "AL", "FL", "AR")  # engine[0..3] order of the F450
WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3
TURB_TYPE_TUSTIN = 4           # FGWinds::ttTustin
TURB_SEVERITY = 3              # MIL-F-8785C exceedance index; only matters above 1000 ft,
                               # but 0 would switch turbulence off


@dataclass(frozen=True)
class DynamicsConfig:
    """Simulator settings. Units in the names or comments; ranges are the supported ones.

    Frozen, so the shared default instance cannot be changed by accident; make
    variants with ``dataclasses.replace``.
    """

    physics_hz: float = 300.0        # JSBSim + rate-loop rate, Hz; >= 250
    outer_hz: float = 100.0          # velocity/attitude loop and terrain-update rate, Hz; 50..physics_hz
                                     # (rounded to physics_hz / a whole number)
    crash_speed_mps: float = 3.0     # touchdown vertical speed above which it is a crash, m/s; > 0
    crash_tilt_deg: float = 45.0     # tilt at contact above which it is a crash, deg; 0..90
    edge_strike_m: float = 0.1       # gear buried this deep by a surface step is a crash, m; >= 0
    max_tilt_deg: float = 25.0       # autopilot tilt limit, deg; 5..40
    spinup_s: float = 0.5            # motors spun up to hover, airframe held, before t = 0, s; >= 0.3
    ref_lat_deg: float = 47.3769     # geodetic latitude of the world origin, deg; |lat| < 80
    ref_lon_deg: float = 8.5417      # longitude of the world origin, deg
    gains: AutopilotGains = field(default_factory=AutopilotGains)  # autopilot gains and limits


# Messages the packaged F450 always produces; harmless, so kept out of the warnings:
# its fdm_config says version 3.0 (JSBSim wants 2.0) and its IMU system declares
# some sensor names twice.
_KNOWN_F450_NOISE = ("YOU HAVE AN INCOMPATIBLE CFG FILE", "Failed to tie property fcs/")
_JSBSIM_LEVELS = {jsbsim.LogLevel.WARN: logging.WARNING, jsbsim.LogLevel.ERROR: logging.ERROR,
                  jsbsim.LogLevel.FATAL: logging.CRITICAL}


class _JSBSimToLogging(jsbsim.FGLogger):
    """JSBSim log records to Python ``logging`` (JSBSim prints to stdout by default)."""

    def __init__(self) -> None:
        super().__init__()
        self._level = logging.DEBUG
        self._parts: list[str] = []

    def set_level(self, level: jsbsim.LogLevel) -> None:
        self._level = _JSBSIM_LEVELS.get(level, logging.DEBUG)
        self._parts = []

    def file_location(self, filename: str, line: int) -> None:
        self._parts.append(f"{filename}:{line}: ")

    def message(self, message: str) -> None:
        self._parts.append(message)

    def format(self, format: jsbsim.LogFormat) -> None:  # colours mean nothing in a log
        pass

    def flush(self) -> None:
        text = " ".join("".join(self._parts).split())
        self._parts = []
        if not text:
            return
        level = logging.DEBUG if text.startswith(_KNOWN_F450_NOISE) else self._level
        jsbsim_log.log(level, "%s", text)


_LOGGER = _JSBSimToLogging()


def _load_fdm(dt_s: float) -> jsbsim.FGFDMExec:
    """A JSBSim instance with the packaged F450 loaded, stepping at ``dt_s``, logging quietly."""
    jsbsim.set_logger(_LOGGER)  # per thread in JSBSim, so set on every load
    fdm = jsbsim.FGFDMExec(root_dir=jsbsim.get_default_root_dir())
    fdm.set_debug_level(0)
    if not fdm.load_model(MODEL):
        raise RuntimeError(f"JSBSim could not load {MODEL} from {jsbsim.get_default_root_dir()}")
    fdm.set_dt(dt_s)
    return fdm


class _FlatEarth:
    """Local tangent-plane map (x east, y north, m) about a reference lat/lon on WGS84."""

    def __init__(self, lat0_deg: float, lon0_deg: float):
        self.lat0 = math.radians(lat0_deg)
        self.lon0 = math.radians(lon0_deg)
        s2 = math.sin(self.lat0) ** 2
        meridian = WGS84_A_M * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s2) ** 1.5
        normal = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s2)
        self.m_per_rad_lat = meridian
        self.m_per_rad_lon = normal * math.cos(self.lat0)

    def to_xy(self, lat_rad: float, lon_rad: float) -> tuple[float, float]:
        """World (x, y), m, of a geodetic lat/lon in rad."""
        return ((lon_rad - self.lon0) * self.m_per_rad_lon,
                (lat_rad - self.lat0) * self.m_per_rad_lat)

    def to_latlon(self, x: float, y: float) -> tuple[float, float]:
        """Geodetic (lat, lon), rad, of world (x, y) in m."""
        return self.lat0 + y / self.m_per_rad_lat, self.lon0 + x / self.m_per_rad_lon


class _Nodes:
    """JSBSim property nodes read or written every step (a node is ~6x faster than a name)."""

    def __init__(self, fdm: jsbsim.FGFDMExec):
        pm = fdm.get_property_manager()

        def node(name: str):
            n = pm.get_node(name)
            if n is None:
                raise RuntimeError(f"JSBSim property {name} missing from {MODEL}")
            return n

        self.lat = node("position/lat-geod-rad")
        self.lon = node("position/long-gc-rad")
        self.h = node("position/h-sl-meters")
        self.vn, self.ve, self.vd = (node(f"velocities/v-{a}-fps") for a in ("north", "east", "down"))
        self.phi, self.theta, self.psi = (node(f"attitude/{a}-rad") for a in ("phi", "theta", "psi"))
        self.p, self.q, self.r = (node(f"velocities/{a}-rad_sec") for a in "pqr")
        self.pdot, self.qdot, self.rdot = (node(f"accelerations/{a}dot-rad_sec2") for a in "pqr")
        self.wow = node("gear/wow")
        self.terrain_ft = node("position/terrain-elevation-asl-ft")
        self.motors = tuple(node(f"fcs/cmd{m}_ext_nd") for m in MOTORS)
        self.propagate = node("simulation/models/FGPropagate/enabled")


@dataclass(frozen=True, slots=True)
class DynamicsState:
    """The vehicle at one instant, in the world frame of the module docstring."""

    x_m: float           # east
    y_m: float           # north
    z_m: float           # up, above the z = 0 ground plane
    vx_mps: float        # ground velocity east
    vy_mps: float        # ground velocity north
    vz_mps: float        # ground velocity up
    roll_rad: float      # right wing down positive
    pitch_rad: float     # nose up positive
    yaw_rad: float       # in [-pi, pi), 0 facing east, CCW positive
    agl_m: float         # CG above the surface under it
    on_ground: bool      # the episode's contact happened (state frozen since)


class Dynamics:
    """The F450 in JSBSim under velocity-command autopilot, on a rooftop world.

    Usage: ``reset(...)`` once per trial, then ``step(...)`` per camera frame,
    ``state()`` to read the vehicle. Each reset loads a fresh JSBSim instance.
    """

    def __init__(self, cfg: DynamicsConfig = DynamicsConfig()):
        # Written so that NaN fails too; an infinite rate would make dt zero.
        if not (math.isfinite(cfg.physics_hz) and cfg.physics_hz >= 250.0):
            raise ValueError(f"physics_hz must be a finite rate >= 250 Hz, got {cfg.physics_hz}")
        if not (math.isfinite(cfg.outer_hz) and cfg.outer_hz > 0.0):
            raise ValueError(f"outer_hz must be a finite rate > 0 Hz, got {cfg.outer_hz}")
        self.cfg = cfg
        self.dt = 1.0 / cfg.physics_hz
        # The outer loops run every `decimation` physics steps (nearest whole number).
        self._decimation = max(1, int(round(cfg.physics_hz / cfg.outer_hz)))
        self._map = _FlatEarth(cfg.ref_lat_deg, cfg.ref_lon_deg)
        # JSBSim and the autopilot come with the first reset: the autopilot needs the
        # mass and inertia, which JSBSim fills in only on RunIC of a loaded model.
        self._fdm: jsbsim.FGFDMExec | None = None
        self._n: _Nodes | None = None
        self._ap: Autopilot | None = None
        self._ground: Callable[[float, float], float] = lambda x, y: 0.0
        self._terrain_m = 0.0
        self._tick = 0
        self._done = True
        self._on_ground = False
        self.touchdown_vz = math.nan

    def _new_fdm(self) -> tuple[jsbsim.FGFDMExec, _Nodes]:
        """A freshly loaded, initialised F450 and its property nodes.

        Every reset builds a new instance (about 4 ms): JSBSim's
        ``reset_to_initial_conditions`` leaves state behind that changes later
        trials in the last bits, and trials must repeat bitwise.
        """
        fdm = _load_fdm(self.dt)
        return fdm, _Nodes(fdm)

    def _read_vehicle(self) -> VehicleParams:
        """Autopilot constants with mass and inertia taken from the loaded model (after RunIC)."""
        f = self._fdm
        return VehicleParams(
            mass_kg=f.get_property_value("inertia/mass-slugs") * SLUG_KG,
            ixx_kgm2=f.get_property_value("inertia/ixx-slugs_ft2") * SLUGFT2_KGM2,
            iyy_kgm2=f.get_property_value("inertia/iyy-slugs_ft2") * SLUGFT2_KGM2,
            izz_kgm2=f.get_property_value("inertia/izz-slugs_ft2") * SLUGFT2_KGM2,
        )

    @property
    def t(self) -> float:
        """Sim time since the last reset, s."""
        return self._tick * self.dt

    # -- reset -------------------------------------------------------------

    def reset(self, x: float, y: float, z: float, yaw: float, *,
              ground_height_fn: Callable[[float, float], float],
              wind_mps: float = 0.0, wind_dir_deg: float = 0.0,
              gust_mps: float = 0.0, seed: int = 0) -> None:
        """Start hovering (level, zero velocity, motors at hover) at world (x, y, z).

        ``z``: altitude above the z = 0 ground plane, m (start well above any roof,
        e.g. 70..110 m). ``yaw``: rad, CCW from east. ``ground_height_fn(x, y)``:
        surface height (m, world z) under a point. ``wind_mps``: steady wind
        speed, m/s, >= 0. ``wind_dir_deg``: direction the wind blows towards,
        deg CCW from +x (east). ``gust_mps``: turbulence intensity sigma_w, m/s,
        >= 0 (see module docstring). ``seed``: turbulence seed, int.
        """
        if wind_mps < 0.0 or gust_mps < 0.0:
            raise ValueError("wind_mps and gust_mps must be >= 0")
        self._ground = ground_height_fn
        self._terrain_m = float(ground_height_fn(x, y))
        if z - self._terrain_m <= GEAR_HEIGHT_M:
            raise ValueError(f"start z={z} m is not above the surface ({self._terrain_m} m)")
        self._fdm, self._n = self._new_fdm()
        self._set_initial_conditions(x, y, z, yaw)
        if self._ap is None:  # the first reset: mass properties of the model just initialised
            self._ap = Autopilot(self.cfg.gains, self._read_vehicle(), math.radians(self.cfg.max_tilt_deg),
                                 outer_dt_s=self.dt * self._decimation, inner_dt_s=self.dt)
        self._set_atmosphere(wind_mps, wind_dir_deg, gust_mps, seed)
        self._spin_up()
        self._ap.reset(wrap_pi(yaw))
        self._tick = 0
        self._done = False
        self._on_ground = False
        self.touchdown_vz = math.nan
        log.debug("reset at (%.1f, %.1f, %.1f) yaw %.2f wind %.1f m/s to %.0f deg gust %.2f seed %d",
                  x, y, z, yaw, wind_mps, wind_dir_deg, gust_mps, seed)

    def _set_initial_conditions(self, x: float, y: float, z: float, yaw: float) -> None:
        """Load the JSBSim initial state: position, level attitude, zero ground speed."""
        f = self._fdm
        lat, lon = self._map.to_latlon(x, y)
        psi = (math.pi / 2.0 - yaw) % (2.0 * math.pi)
        ic = {"ic/lat-geod-rad": lat, "ic/long-gc-rad": lon, "ic/h-sl-ft": z / FT_M,
              "ic/terrain-elevation-ft": self._terrain_m / FT_M,
              "ic/phi-rad": 0.0, "ic/theta-rad": 0.0, "ic/psi-true-rad": psi,
              "ic/vn-fps": 0.0, "ic/ve-fps": 0.0, "ic/vd-fps": 0.0,
              "ic/p-rad_sec": 0.0, "ic/q-rad_sec": 0.0, "ic/r-rad_sec": 0.0}
        for name, value in ic.items():
            f.set_property_value(name, value)
        f.run_ic()

    def _set_atmosphere(self, wind_mps: float, wind_dir_deg: float, gust_mps: float,
                        seed: int) -> None:
        """Steady wind, turbulence model and the seeds of JSBSim's random generators."""
        f = self._fdm
        d = math.radians(wind_dir_deg)
        f.set_property_value("atmosphere/wind-north-fps", wind_mps * math.sin(d) / FT_M)
        f.set_property_value("atmosphere/wind-east-fps", wind_mps * math.cos(d) / FT_M)
        f.set_property_value("atmosphere/wind-down-fps", 0.0)
        turbulent = gust_mps > 0.0
        f.set_property_value("atmosphere/turb-type", TURB_TYPE_TUSTIN if turbulent else 0)
        f.set_property_value("atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps",
                             10.0 * gust_mps / FT_M)
        f.set_property_value("atmosphere/turbulence/milspec/severity",
                             TURB_SEVERITY if turbulent else 0)
        # A fresh generator for the winds on every reset makes trials repeat bitwise.
        f.set_property_value("atmosphere/randomseed", int(seed) % 2**31)
        f.set_property_value("simulation/randomseed", int(seed) % 2**31)

    def _spin_up(self) -> None:
        """Run the motors up to hover thrust with the airframe held, so t = 0 is a hover."""
        n = self._n
        u = self._ap.hover_throttle()
        for m in n.motors:
            m.set_double_value(u)
        n.terrain_ft.set_double_value(self._terrain_m / FT_M)
        n.propagate.set_double_value(0.0)  # FGPropagate off: forces computed, state frozen
        for _ in range(int(round(self.cfg.spinup_s / self.dt))):
            self._fdm.run()
        n.propagate.set_double_value(1.0)

    # -- stepping ----------------------------------------------------------

    def step(self, vx: float, vy: float, vz: float, yaw_rate: float,
             duration_s: float) -> str | None:
        """Fly ``duration_s`` (s, rounded to whole physics steps) on a velocity command.

        ``vx`` forward, ``vy`` left, ``vz`` up, m/s, in the level-heading frame;
        ``yaw_rate`` rad/s CCW. Returns ``"touchdown"`` or ``"crash"`` on the
        step of first contact (integration then stops for good), else None.
        """
        if self._done:
            return None
        steps = int(round(duration_s / self.dt))
        if steps <= 0:
            raise ValueError(f"duration_s={duration_s} is shorter than one physics step")
        cmd = (float(vx), float(vy), float(vz), float(yaw_rate))
        n, ap, run, dec = self._n, self._ap, self._fdm.run, self._decimation
        m0, m1, m2, m3 = n.motors
        for _ in range(steps):
            if self._tick % dec == 0:
                result = self._outer(cmd)
                if result is not None:
                    return result
            u = ap.update_rate(n.p.get_double_value(), n.q.get_double_value(),
                               n.r.get_double_value(), n.pdot.get_double_value(),
                               n.qdot.get_double_value(), n.rdot.get_double_value())
            m0.set_double_value(u[0])
            m1.set_double_value(u[1])
            m2.set_double_value(u[2])
            m3.set_double_value(u[3])
            run()
            self._tick += 1
            if n.wow.get_double_value() > 0.5:
                return self._contact(penetration_m=0.0)
        return None

    def _outer(self, cmd: tuple[float, float, float, float]) -> str | None:
        """Terrain update (with roof-edge check) and the autopilot's outer loops."""
        n = self._n
        x, y = self._map.to_xy(n.lat.get_double_value(), n.lon.get_double_value())
        surface = float(self._ground(x, y))
        if surface != self._terrain_m:
            self._terrain_m = surface
            n.terrain_ft.set_double_value(surface / FT_M)
            buried = surface - (n.h.get_double_value() - GEAR_HEIGHT_M)
            if buried > 0.0:  # a surface step came up through the gear: contact now
                return self._contact(penetration_m=buried)
        vel = (n.ve.get_double_value() * FT_M, n.vn.get_double_value() * FT_M,
               -n.vd.get_double_value() * FT_M)
        self._ap.update_outer(cmd, vel, n.phi.get_double_value(), n.theta.get_double_value(),
                              math.pi / 2.0 - n.psi.get_double_value())
        return None

    def _contact(self, penetration_m: float) -> str:
        """Classify the first contact, freeze the simulation and report it."""
        n = self._n
        self.touchdown_vz = -n.vd.get_double_value() * FT_M
        tilt = tilt_rad(n.phi.get_double_value(), n.theta.get_double_value())
        crashed = (abs(self.touchdown_vz) > self.cfg.crash_speed_mps
                   or tilt > math.radians(self.cfg.crash_tilt_deg)
                   or penetration_m > self.cfg.edge_strike_m)
        self._done = True
        self._on_ground = True
        result = "crash" if crashed else "touchdown"
        log.info("%s at t=%.2f s: vz %.2f m/s, tilt %.1f deg, surface %.2f m",
                 result, self.t, self.touchdown_vz, math.degrees(tilt), self._terrain_m)
        return result

    # -- output ------------------------------------------------------------

    def state(self) -> DynamicsState:
        """The vehicle now (frames as in the module docstring); frozen at the contact once it happened."""
        n = self._n
        if n is None:
            raise RuntimeError("Dynamics.state() before the first reset()")
        x, y = self._map.to_xy(n.lat.get_double_value(), n.lon.get_double_value())
        z = n.h.get_double_value()
        return DynamicsState(
            x_m=x, y_m=y, z_m=z,
            vx_mps=n.ve.get_double_value() * FT_M,
            vy_mps=n.vn.get_double_value() * FT_M,
            vz_mps=-n.vd.get_double_value() * FT_M,
            roll_rad=n.phi.get_double_value(),
            pitch_rad=n.theta.get_double_value(),
            yaw_rad=wrap_pi(math.pi / 2.0 - n.psi.get_double_value()),
            agl_m=z - float(self._ground(x, y)),
            on_ground=self._on_ground,
        )
