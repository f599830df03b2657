"""A congested SUMO highway for pre-training before NGSIM US-101 (``cdstraj simulate``).

The default :class:`~cdstraj_jax.data.simulate.SimConfig` is free-flowing 120 km/h traffic
(the bundled data: median speed 26.6 m/s), while US-101 in the NGSIM recordings is congested
(median 14.1 m/s, 5th percentile 1.5 m/s on the 14 training scenes of ``configs/ngsim.py``).
This scenario keeps the road and the vehicle mix and changes only what makes the traffic
congested: a 20 m/s (72 km/h) limit, a demand above the merge's capacity and a short
acceleration lane, so queues and stop-and-go waves form upstream of the merge. On seed 0
(60 s after a 300 s warm-up) its speeds are 1.8 / 13.5 / 16.4 / 17.2 / 19.1 m/s at the
5 / 25 / 50 / 75 / 95th percentiles, against 1.5 / 11.8 / 14.1 / 16.7 / 19.3 m/s on the
US-101 training scenes. Only training scenes were looked at to choose it.

    cdstraj simulate --config configs/sumo_us101.py --out sumo_us101.parquet
    python benchmarks/reproduce_ngsim.py --pretrain-data sumo_us101.parquet ...
"""

from cdstraj_jax.data.simulate import SimConfig


def get_config() -> SimConfig:
    return SimConfig(
        name="sumo_us101",
        duration_s=120.0,
        warmup_s=300.0,
        speed_limit_m_s=20.0,
        main_flow_veh_h=6000.0,
        on_ramp_flow_veh_h=2400.0,
        accel_lane_m=100.0,
    )
