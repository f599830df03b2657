"""A SUMO highway scenario: merge, diverge, cars and trucks, continuous lane changes.

:func:`simulate` writes a plain-XML network (nodes, edges, connections), builds it with
``netconvert``, writes the demand (vehicle types and Poisson flows), runs ``sumo`` with the
sublane lane-change model and returns the path of the floating car data (FCD) it wrote.
:func:`read_simulation` turns that FCD into the canonical track table with
:mod:`cdstraj_jax.data.formats.sumo`; :func:`simulate_tracks` does both and writes the table
(``cdstraj simulate``).

The scenario (all sizes are fields of :class:`SimConfig`; defaults in metres)::

    0          600        850                    1350       1550          2000
    |--- up ---|== acc ===|-------- mid ---------|== dec ===|---- down ----|
      3 lanes    3 + accel.     3 lanes            3 + decel.    3 lanes
        onramp_/  (lane drop at 850: merge left)              \\_offramp

The carriageway runs along +x; its left border is ``y = 0`` and the lanes lie below it (SUMO's
right-hand traffic, lane index 0 = rightmost). The on-ramp curves in from ``ramp_offset_m``
below the road and joins the acceleration lane tangentially; the off-ramp leaves the
deceleration lane the same way. The ramp lanes carry a lane ``<param key="cdstraj.lane">`` so
the reader numbers them as the acceleration/deceleration lane they join (``lanes + 1``), not as
a one-lane road of their own.

SUMO is the optional ``sim`` extra (``pip install 'cdstraj-jax[sim]'``, the ``eclipse-sumo``
wheel). Nothing here is imported by the rest of the package, so everything else works without
it; :class:`SumoNotFoundError` says how to install it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa

from cdstraj_jax.errors import InputError
from cdstraj_jax.io import atomic_dir

_INSTALL_HINT = (
    "install the 'sim' extra (pip install 'cdstraj-jax[sim]', which brings the eclipse-sumo "
    "wheel), or put SUMO's bin directory on PATH / set SUMO_HOME"
)


class SumoNotFoundError(InputError):
    """SUMO (``sumo`` and ``netconvert``) is not installed or cannot be found.

    An :class:`InputError` (with no path) so that the CLI reports it in one line, exit 2.
    """

    def __init__(self, message: str):
        super().__init__(None, message)


@dataclasses.dataclass(frozen=True)
class VehicleTypeSpec:
    """One SUMO ``<vType>`` of the demand mix.

    Attributes:
        id: the vType id (what the FCD's ``type`` attribute shows).
        vclass: SUMO vehicle class (``passenger``, ``truck``, ``trailer``, ...); the track
            table's ``agent_type`` is derived from it.
        share: fraction of all vehicles of this type within its group (cars or trucks); the
            group shares come from :attr:`SimConfig.truck_share`.
        length_m: length, metres.
        width_m: width, metres.
        max_speed_m_s: maximum speed, metres per second.
        accel_m_s2: IDM maximum acceleration, m/s^2.
        decel_m_s2: IDM comfortable deceleration, m/s^2.
        tau_s: desired time headway, seconds.
        min_gap_m: standstill gap, metres.
        speed_factor: mean desired speed relative to the speed limit.
        speed_dev: standard deviation of the speed factor (SUMO's ``speedDev``; SUMO draws
            a normal distribution truncated to [0.2, 2] around ``speed_factor``).
    """

    id: str
    vclass: str
    share: float
    length_m: float
    width_m: float
    max_speed_m_s: float
    accel_m_s2: float
    decel_m_s2: float
    tau_s: float
    min_gap_m: float
    speed_factor: float
    speed_dev: float


CAR_TYPES = (
    VehicleTypeSpec(
        "car_compact", "passenger", 0.35, 4.10, 1.75, 50.0, 2.0, 3.0, 1.0, 2.0, 1.0, 0.10
    ),
    VehicleTypeSpec(
        "car_sedan", "passenger", 0.45, 4.70, 1.83, 55.0, 2.2, 3.0, 1.0, 2.0, 1.05, 0.10
    ),
    VehicleTypeSpec("car_suv", "passenger", 0.20, 5.10, 2.00, 50.0, 1.8, 3.0, 1.2, 2.0, 1.0, 0.08),
)
TRUCK_TYPES = (
    VehicleTypeSpec("truck_rigid", "truck", 0.35, 10.0, 2.50, 25.0, 0.9, 2.0, 1.6, 2.5, 0.95, 0.04),
    VehicleTypeSpec(
        "truck_semi", "trailer", 0.65, 16.5, 2.55, 25.0, 0.7, 2.0, 1.8, 2.5, 0.95, 0.04
    ),
)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Every size and switch of the simulated highway (metres, seconds, vehicles per hour).

    Attributes:
        name: scenario name; the FCD is ``<name>_seed<seed>.xml`` and that stem is the scene.
        seed: SUMO's random seed (departures, vehicle types, speed factors). Same seed, same
            config and same SUMO version give the same trajectories.
        duration_s: recorded duration after the warm-up, seconds.
        warmup_s: simulated time before recording starts (lets the empty road fill), seconds.
        step_s: simulation step (``--step-length``), seconds.
        fcd_period_s: FCD output period, seconds (a multiple of ``step_s``).
        lateral_resolution_m: sublane width (``--lateral-resolution``); lane changes are then
            continuous lateral motion at the vehicles' lateral speed.
        lanes: through lanes of the carriageway.
        lane_width_m: lane width, metres.
        road_length_m: length of the carriageway, metres.
        merge_x_m: where the on-ramp joins (start of the acceleration lane), metres.
        accel_lane_m: length of the acceleration lane (it ends in a lane drop), metres.
        diverge_x_m: where the off-ramp leaves (end of the deceleration lane), metres.
        decel_lane_m: length of the deceleration lane, metres.
        ramp_length_m: longitudinal extent of each ramp curve, metres.
        ramp_offset_m: how far below the carriageway's right edge the ramps start/end, metres.
        speed_limit_m_s: carriageway speed limit (33.33 m/s = 120 km/h).
        ramp_speed_m_s: ramp speed limit (22.22 m/s = 80 km/h).
        main_flow_veh_h: vehicles per hour entering at the start of the carriageway.
        on_ramp_flow_veh_h: vehicles per hour entering from the on-ramp.
        off_ramp_share: fraction of the carriageway's vehicles that leave by the off-ramp.
        truck_share: fraction of trucks (:data:`TRUCK_TYPES`); the rest are :data:`CAR_TYPES`.
        car_types: the car vTypes.
        truck_types: the truck vTypes.
        car_follow_model: SUMO car-following model.
        max_speed_lat_m_s: maximum lateral speed during lane changes, m/s.
        lc_strategic: SL2015 eagerness for lane changes the route needs (ramps); 3 makes
            exiting and merging vehicles move over early enough not to stop at a lane end.
        lc_cooperative: willingness to make room for merging vehicles.
        lc_assertive: willingness to accept smaller gaps; 2 keeps the merge flowing.
        lc_speed_gain: eagerness to overtake.
        lc_keep_right: eagerness to return to the right.
    """

    name: str = "sumo_highway"
    seed: int = 0
    duration_s: float = 120.0
    warmup_s: float = 90.0
    step_s: float = 0.1
    fcd_period_s: float = 0.1
    lateral_resolution_m: float = 0.8
    lanes: int = 3
    lane_width_m: float = 3.5
    road_length_m: float = 2000.0
    merge_x_m: float = 600.0
    accel_lane_m: float = 250.0
    diverge_x_m: float = 1550.0
    decel_lane_m: float = 200.0
    ramp_length_m: float = 400.0
    ramp_offset_m: float = 50.0
    speed_limit_m_s: float = 33.33
    ramp_speed_m_s: float = 22.22
    main_flow_veh_h: float = 2700.0
    on_ramp_flow_veh_h: float = 450.0
    off_ramp_share: float = 0.12
    truck_share: float = 0.15
    car_types: tuple[VehicleTypeSpec, ...] = CAR_TYPES
    truck_types: tuple[VehicleTypeSpec, ...] = TRUCK_TYPES
    car_follow_model: str = "IDM"
    max_speed_lat_m_s: float = 1.0
    lc_strategic: float = 3.0
    lc_cooperative: float = 1.0
    lc_assertive: float = 2.0
    lc_speed_gain: float = 1.0
    lc_keep_right: float = 1.0

    @property
    def scene(self) -> str:
        """The FCD file stem and therefore the track table's scene name."""
        return f"{self.name}_seed{self.seed}"

    def validate(self) -> None:
        """Raises :class:`InputError` for sizes that cannot make a network or a run."""
        if self.lanes < 1:
            raise InputError(None, f"sim.lanes {self.lanes}: need at least 1 lane")
        if self.duration_s <= 0 or self.warmup_s < 0 or self.step_s <= 0:
            raise InputError(None, "sim.duration_s and sim.step_s must be > 0, warmup_s >= 0")
        ratio = self.fcd_period_s / self.step_s
        if self.fcd_period_s <= 0 or abs(ratio - round(ratio)) > 1e-9:
            raise InputError(
                None, f"sim.fcd_period_s {self.fcd_period_s} is not a multiple of step_s"
            )
        xs = (
            self.ramp_length_m,
            self.merge_x_m,
            self.merge_x_m + self.accel_lane_m,
            self.diverge_x_m - self.decel_lane_m,
            self.diverge_x_m,
            self.road_length_m - 1.0,
        )
        if any(b <= a for a, b in zip(xs[:-1], xs[1:], strict=True)) or self.accel_lane_m <= 0:
            raise InputError(
                None,
                "sim geometry: need ramp_length_m < merge_x_m < merge_x_m + accel_lane_m < "
                "diverge_x_m - decel_lane_m < diverge_x_m < road_length_m",
            )
        for name in ("truck_share", "off_ramp_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise InputError(None, f"sim.{name} {getattr(self, name)} is not in [0, 1]")
        if not self.car_types or (self.truck_share > 0 and not self.truck_types):
            raise InputError(None, "sim.car_types / sim.truck_types must not be empty")


def load_sim_config(
    path: str | os.PathLike | None,
    overrides=(),
    *,
    seed: int | None = None,
    duration_s: float | None = None,
) -> SimConfig:
    """The scenario of ``cdstraj simulate``: a config file's ``get_config()`` or the defaults.

    Args:
        path: a file in ``configs/`` whose ``get_config()`` returns a :class:`SimConfig`
            (``configs/sumo_us101.py``); ``None``: :class:`SimConfig` with a 600 s recording.
        overrides: ``"key=value"`` field overrides (``"main_flow_veh_h=4000"``).
        seed, duration_s: ``--seed`` / ``--duration``; ``None`` keeps the config's.

    Raises:
        InputError: a missing file, one whose ``get_config()`` is not a :class:`SimConfig`,
            an unknown field or a value that does not parse.
    """
    from cdstraj_jax.config import load_config, override

    if path is None:
        cfg = override(SimConfig(duration_s=600.0), list(overrides))
    else:
        cfg = load_config(path, list(overrides), kind=SimConfig)
    if seed is not None:
        cfg = dataclasses.replace(cfg, seed=seed)
    if duration_s is not None:
        cfg = dataclasses.replace(cfg, duration_s=duration_s)
    return cfg


# --------------------------------------------------------------------------------------------
# Finding SUMO


def find_sumo() -> dict[str, str]:
    """Locates the ``sumo`` and ``netconvert`` binaries.

    Order: the ``eclipse-sumo`` wheel (``import sumo``; ``sumo.SUMO_HOME/bin``), then
    ``$SUMO_HOME/bin``, then ``PATH``. The wheel comes first because it is the version the
    ``sim`` extra pins (and the one the bundled data was made with).

    Returns:
        ``{"sumo": path, "netconvert": path, "home": SUMO_HOME or ""}``.

    Raises:
        SumoNotFoundError: none of them has both binaries.
    """
    homes = []
    try:
        import sumo as sumo_wheel  # the eclipse-sumo wheel

        homes.append(sumo_wheel.SUMO_HOME)
    except ImportError:
        pass
    if os.environ.get("SUMO_HOME"):
        homes.append(os.environ["SUMO_HOME"])
    for home in homes:
        found = {b: os.path.join(home, "bin", b) for b in ("sumo", "netconvert")}
        if all(os.path.isfile(p) and os.access(p, os.X_OK) for p in found.values()):
            return {**found, "home": home}
    found = {b: shutil.which(b) for b in ("sumo", "netconvert")}
    if all(found.values()):
        return {**found, "home": os.environ.get("SUMO_HOME", "")}
    raise SumoNotFoundError(f"SUMO (sumo and netconvert) not found: {_INSTALL_HINT}")


def sumo_version(binaries: dict[str, str] | None = None) -> str:
    """The version of the ``sumo`` binary :func:`find_sumo` picks, e.g. ``"1.28.0"``."""
    binaries = binaries or find_sumo()
    out = _run([binaries["sumo"], "--version"], binaries, cwd=None).stdout
    m = re.search(r"Eclipse SUMO sumo (?:Version )?v?(\S+)", out)
    return m.group(1) if m else out.splitlines()[0].strip()


def _run(cmd: list[str], binaries: dict[str, str], cwd) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    if binaries.get("home"):
        env["SUMO_HOME"] = binaries["home"]
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        tail = " | ".join((proc.stderr or proc.stdout).strip().splitlines()[-5:])
        raise RuntimeError(f"{os.path.basename(cmd[0])} failed (exit {proc.returncode}): {tail}")
    return proc


# --------------------------------------------------------------------------------------------
# Network and demand as plain XML


def _bezier(p0, p1, p2, p3, n: int = 16) -> str:
    t = np.linspace(0.0, 1.0, n)[:, None]
    pts = (
        (1 - t) ** 3 * np.asarray(p0)
        + 3 * (1 - t) ** 2 * t * np.asarray(p1)
        + 3 * (1 - t) * t**2 * np.asarray(p2)
        + t**3 * np.asarray(p3)
    )
    return " ".join(f"{x:.2f},{y:.2f}" for x, y in pts)


def network_xml(cfg: SimConfig) -> dict[str, str]:
    """The plain-XML network: ``{"nodes": ..., "edges": ..., "connections": ...}`` texts.

    Edges run along +x with their geometry on the carriageway's left border (``y = 0``;
    SUMO's default ``spreadType="right"`` puts the lanes below it). Ramps end/start on the
    right border of the acceleration/deceleration lane, tangentially, so the junctions are
    a few metres long.
    """
    n, w = cfg.lanes, cfg.lane_width_m
    acc_end = cfg.merge_x_m + cfg.accel_lane_m
    dec_beg = cfg.diverge_x_m - cfg.decel_lane_m
    right = -n * w  # right border of the through lanes = left border of the added lane
    r0 = cfg.merge_x_m - cfg.ramp_length_m
    r1 = cfg.diverge_x_m + cfg.ramp_length_m
    low = right - cfg.ramp_offset_m
    third = cfg.ramp_length_m / 3
    on_shape = _bezier((r0, low), (r0 + third, low), (cfg.merge_x_m - third, right),
                       (cfg.merge_x_m, right))  # fmt: skip
    off_shape = _bezier((cfg.diverge_x_m, right), (cfg.diverge_x_m + third, right),
                        (r1 - third, low), (r1, low))  # fmt: skip
    nodes = [
        ("start", 0.0, 0.0, "dead_end"),
        ("merge", cfg.merge_x_m, 0.0, "priority"),
        ("accend", acc_end, 0.0, "priority"),
        ("decbeg", dec_beg, 0.0, "priority"),
        ("diverge", cfg.diverge_x_m, 0.0, "priority"),
        ("end", cfg.road_length_m, 0.0, "dead_end"),
        ("onstart", r0, low, "dead_end"),
        ("offend", r1, low, "dead_end"),
    ]
    nod = "\n".join(
        f'  <node id="{i}" x="{x:.2f}" y="{y:.2f}" type="{t}"/>' for i, x, y, t in nodes
    )
    main = f'speed="{cfg.speed_limit_m_s}" priority="3" width="{w}"'
    ramp = f'speed="{cfg.ramp_speed_m_s}" priority="1" width="{w}"'
    ramp_lane = f'<lane index="0"><param key="cdstraj.lane" value="{n + 1}"/></lane>'
    edges = [
        f'  <edge id="up" from="start" to="merge" numLanes="{n}" {main}/>',
        f'  <edge id="acc" from="merge" to="accend" numLanes="{n + 1}" {main}/>',
        f'  <edge id="mid" from="accend" to="decbeg" numLanes="{n}" {main}/>',
        f'  <edge id="dec" from="decbeg" to="diverge" numLanes="{n + 1}" {main}/>',
        f'  <edge id="down" from="diverge" to="end" numLanes="{n}" {main}/>',
        f'  <edge id="onramp" from="onstart" to="merge" numLanes="1" {ramp} '
        f'shape="{on_shape}">{ramp_lane}</edge>',
        f'  <edge id="offramp" from="diverge" to="offend" numLanes="1" {ramp} '
        f'shape="{off_shape}">{ramp_lane}</edge>',
    ]
    con = []

    def c(a, b, la, lb):
        con.append(f'  <connection from="{a}" to="{b}" fromLane="{la}" toLane="{lb}"/>')

    for i in range(n):
        c("up", "acc", i, i + 1)  # the acceleration lane is added on the right (index 0)
        c("acc", "mid", i + 1, i)  # acc lane 0 has no successor: a lane drop, merge left
        c("mid", "dec", i, i + 1)
        c("dec", "down", i + 1, i)
    c("onramp", "acc", 0, 0)
    c("mid", "dec", 0, 0)  # rightmost lane also feeds the deceleration lane
    c("dec", "offramp", 0, 0)
    return {
        "nodes": f"<nodes>\n{nod}\n</nodes>\n",
        "edges": "<edges>\n" + "\n".join(edges) + "\n</edges>\n",
        "connections": "<connections>\n" + "\n".join(con) + "\n</connections>\n",
    }


def routes_xml(cfg: SimConfig) -> str:
    """The demand: the vTypes in one ``vTypeDistribution`` and three Poisson flows."""
    end = cfg.warmup_s + cfg.duration_s
    types = []
    groups = ((cfg.car_types, 1.0 - cfg.truck_share), (cfg.truck_types, cfg.truck_share))
    for specs, group_share in groups:
        total = sum(s.share for s in specs) or 1.0
        for s in specs:
            p = group_share * s.share / total
            if p <= 0:
                continue
            types.append(
                f'    <vType id="{s.id}" vClass="{s.vclass}" probability="{p:.6f}" '
                f'length="{s.length_m}" width="{s.width_m}" minGap="{s.min_gap_m}" '
                f'maxSpeed="{s.max_speed_m_s}" accel="{s.accel_m_s2}" decel="{s.decel_m_s2}" '
                f'tau="{s.tau_s}" speedFactor="{s.speed_factor}" speedDev="{s.speed_dev}" '
                f'carFollowModel="{cfg.car_follow_model}" laneChangeModel="SL2015" '
                f'latAlignment="center" maxSpeedLat="{cfg.max_speed_lat_m_s}" '
                f'lcStrategic="{cfg.lc_strategic}" lcCooperative="{cfg.lc_cooperative}" '
                f'lcAssertive="{cfg.lc_assertive}" lcSpeedGain="{cfg.lc_speed_gain}" '
                f'lcKeepRight="{cfg.lc_keep_right}"/>'
            )
    main_exit = cfg.main_flow_veh_h * cfg.off_ramp_share / 3600.0
    main_through = cfg.main_flow_veh_h * (1.0 - cfg.off_ramp_share) / 3600.0
    ramp_rate = cfg.on_ramp_flow_veh_h / 3600.0
    flows = []
    for fid, route, rate, lane in (
        ("through", "up acc mid dec down", main_through, "random"),
        ("exit", "up acc mid dec offramp", main_exit, "random"),
        ("enter", "onramp acc mid dec down", ramp_rate, "0"),
    ):
        if rate <= 0:
            continue
        flows.append(
            f'    <flow id="{fid}" type="mix" begin="0" end="{end}" period="exp({rate:.6f})" '
            f'departLane="{lane}" departSpeed="max" departPos="base">'
            f'<route edges="{route}"/></flow>'
        )
    return (
        '<routes>\n  <vTypeDistribution id="mix">\n'
        + "\n".join(types)
        + "\n  </vTypeDistribution>\n"
        + "\n".join(flows)
        + "\n</routes>\n"
    )


# --------------------------------------------------------------------------------------------
# Running


def simulate(
    out_dir: str | os.PathLike,
    *,
    seed: int | None = None,
    duration_s: float | None = None,
    config: SimConfig | None = None,
    overwrite: bool = False,
) -> Path:
    """Builds the highway, runs SUMO and returns the path of the FCD XML it wrote.

    ``out_dir`` is built under a temporary name and renamed into place when complete. It then
    holds the plain-XML network (``net.nod.xml``, ``net.edg.xml``, ``net.con.xml``), the built
    network ``net.net.xml``, the demand ``routes.rou.xml``, SUMO's log ``sumo.log``, the FCD
    ``<scene>.xml`` and ``simulation.json`` (config, SUMO version and command lines).

    Args:
        out_dir: the output directory (must not exist unless ``overwrite``).
        seed: SUMO's random seed; overrides ``config.seed``.
        duration_s: recorded duration after the warm-up, seconds; overrides
            ``config.duration_s``.
        config: the scenario; :class:`SimConfig` defaults if omitted.
        overwrite: replace an existing ``out_dir``.

    Returns:
        The FCD path, ``out_dir / f"{config.scene}.xml"``.

    Raises:
        SumoNotFoundError: SUMO is not installed.
        InputError: the config cannot make a network.
        RuntimeError: netconvert or sumo failed (the message carries its last lines).
    """
    cfg = config or SimConfig()
    changes = {k: v for k, v in (("seed", seed), ("duration_s", duration_s)) if v is not None}
    cfg = dataclasses.replace(cfg, **changes)
    cfg.validate()
    binaries = find_sumo()
    version = sumo_version(binaries)
    out_dir = Path(out_dir)
    fcd_name = f"{cfg.scene}.xml"
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o777 & ~umask)  # mkdtemp makes it 0700
        net = network_xml(cfg)
        (tmp / "net.nod.xml").write_text(net["nodes"])
        (tmp / "net.edg.xml").write_text(net["edges"])
        (tmp / "net.con.xml").write_text(net["connections"])
        (tmp / "routes.rou.xml").write_text(routes_xml(cfg))
        netconvert = [
            binaries["netconvert"],
            "--node-files", "net.nod.xml",
            "--edge-files", "net.edg.xml",
            "--connection-files", "net.con.xml",
            "--output-file", "net.net.xml",
            "--no-turnarounds", "true",
            "--offset.disable-normalization", "true",
            "--seed", str(cfg.seed),
            "--no-warnings", "true",
        ]  # fmt: skip
        sumo = [
            binaries["sumo"],
            "--net-file", "net.net.xml",
            "--route-files", "routes.rou.xml",
            "--begin", "0",
            "--end", _fmt(cfg.warmup_s + cfg.duration_s),
            "--step-length", _fmt(cfg.step_s),
            "--lateral-resolution", _fmt(cfg.lateral_resolution_m),
            "--seed", str(cfg.seed),
            "--fcd-output", fcd_name,
            "--device.fcd.begin", _fmt(cfg.warmup_s),
            "--device.fcd.period", _fmt(cfg.fcd_period_s),
            "--collision.action", "warn",
            "--time-to-teleport", "-1",
            "--no-step-log", "true",
            "--log", "sumo.log",
        ]  # fmt: skip
        _run(netconvert, binaries, cwd=tmp)
        _run(sumo, binaries, cwd=tmp)
        meta = {
            "config": dataclasses.asdict(cfg),
            "scene": cfg.scene,
            "fcd": fcd_name,
            "net": "net.net.xml",
            "routes": "routes.rou.xml",
            "sumo_version": version,
            "commands": [
                [os.path.basename(netconvert[0]), *netconvert[1:]],
                [os.path.basename(sumo[0]), *sumo[1:]],
            ],  # fmt: skip
        }
        (tmp / "simulation.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out_dir / fcd_name


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def simulate_tracks(
    out: str | os.PathLike,
    config: SimConfig | None = None,
    *,
    overwrite: bool = False,
    fcd_dir: str | os.PathLike | None = None,
    seeds: tuple[int, ...] | None = None,
) -> dict:
    """Simulates, converts and writes the track table: ``cdstraj simulate``.

    Args:
        out: the Parquet track table to write (atomically, with
            :func:`cdstraj_jax.data.schema.write_tracks`).
        config: the scenario (:class:`SimConfig` defaults if omitted).
        overwrite: replace an existing ``out`` (and ``fcd_dir``).
        fcd_dir: keep the simulation directory (network, demand, FCD) there; by default it
            is built in a temporary directory and deleted.
        seeds: simulate the scenario once per seed (``config.seed`` is ignored) into
            ``<fcd_dir>/seed<N>`` and write one table with a scene per seed
            (``<name>_seed<N>``), so a scene-wise train/val/test split has scenes to split.

    Returns:
        ``{"out": ..., "fcd": ... or None, "sumo_version": ..., **summarize_tracks(table)}``.

    Raises:
        FileExistsError: ``out`` exists and not ``overwrite``.
        SumoNotFoundError, InputError, RuntimeError: as :func:`simulate`.
    """
    from cdstraj_jax.data.schema import merge_track_summaries, partial_track_summary
    from cdstraj_jax.data.track_store import TrackWriter

    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: exists; refusing to overwrite (pass --overwrite)")
    cfg = config or SimConfig()
    if seeds is not None and len(set(seeds)) != len(seeds):
        raise InputError(None, f"--seeds {list(seeds)}: a seed is repeated")
    with tempfile.TemporaryDirectory(prefix="cdstraj-sim-") as tmp:
        sim_dir = Path(fcd_dir) if fcd_dir is not None else Path(tmp) / "sim"
        # One seed's table in memory at a time; nothing is written at `out` unless every
        # seed simulated (TrackWriter).
        summaries = []
        with TrackWriter(out) as writer:
            if seeds is None:
                fcd = simulate(sim_dir, config=cfg, overwrite=overwrite)
                version_dir = sim_dir
                table = read_simulation(fcd)
                writer.add(table, source=fcd)
                summaries.append(partial_track_summary(table))
            else:
                for seed in seeds:
                    run_cfg = dataclasses.replace(cfg, seed=seed)
                    fcd = simulate(sim_dir / f"seed{seed}", config=run_cfg, overwrite=overwrite)
                    table = read_simulation(fcd)
                    writer.add(table, source=fcd)
                    summaries.append(partial_track_summary(table))
                    del table
                fcd, version_dir = sim_dir, fcd.parent
        version = json.loads((version_dir / "simulation.json").read_text())["sumo_version"]
    return {
        "out": str(out),
        "fcd": str(fcd) if fcd_dir is not None else None,
        "sumo_version": version,
        **merge_track_summaries(summaries),
    }


def read_simulation(fcd_path: str | os.PathLike, **options) -> pa.Table:
    """Reads the FCD that :func:`simulate` wrote into the track table.

    Passes the run's network (lane counts and the ramps' ``cdstraj.lane`` numbers) and its
    vTypes (lengths, widths, classes) to :func:`cdstraj_jax.data.formats.sumo.read`.

    Args:
        fcd_path: the path :func:`simulate` returned.
        **options: further options for the reader (e.g. ``velocity="diff"``).
    """
    from cdstraj_jax.data.formats import sumo as sumo_reader

    fcd_path = Path(fcd_path)
    folder = fcd_path.parent
    options.setdefault("net", folder / "net.net.xml")
    options.setdefault("vtypes", [folder / "routes.rou.xml"])
    return sumo_reader.read([fcd_path], **options)
