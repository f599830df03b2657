"""The simulated highway's scenario: vehicle types and :class:`SimConfig`, every size and switch.

The road (all sizes are fields of :class:`SimConfig`; defaults in metres)::

    0          600        850                    1350       1550          2000
    |--- up ---|== acc ===|-------- mid ---------|== dec ===|---- down ----|
      3 lanes    3 + accel.     3 lanes            3 + decel.    3 lanes
        onramp_/  (lane drop at 850: merge left)              \\_offramp

The carriageway runs along +x; its left border is ``y = 0`` and the lanes lie below it (SUMO's
right-hand traffic, lane index 0 = rightmost). The on-ramp curves in from ``ramp_offset_m``
below the road and joins the acceleration lane tangentially; the off-ramp leaves the
deceleration lane the same way.

:func:`load_sim_config` gives the scenario of ``cdstraj simulate`` (a ``configs/sumo_*.py``
file or the defaults). Nothing here needs SUMO: :mod:`cdstraj_jax.data.sim_network` writes
the scenario as SUMO's plain XML, :mod:`cdstraj_jax.data.simulate` runs it.
"""

from __future__ import annotations

import dataclasses
import os

from cdstraj_jax.errors import InputError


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
