"""A full-size NGSIM-like SUMO freeway: three congested 15-minute scenes (``cdstraj simulate``).

NGSIM US-101 and I-80 are 5-6-lane freeways with an on-ramp, each recorded in three 15-minute
periods. This scenario gives a simulated set of that size or more for the scaling
measurements of issue #28: the default road of :class:`~cdstraj_jax.data.simulate.SimConfig`
(2 km, on-ramp at 600 m, off-ramp at 1550 m) widened to 6 lanes, a 22 m/s (79 km/h) limit,
8000 veh/h on the main road and 2200 veh/h on the on-ramp (more than the merge takes) and a
short (80 m) acceleration lane. A queue forms upstream of the merge and reaches back about
300 m (mean speeds 9-12 m/s from x = 200 to 600 m, 17-19 m/s downstream), with stop-and-go
in it: at x = 400 m the 5 s mean speed of the right-hand lanes swings between 3 and 20 m/s,
and 31 % of the main-lane rows from x = 500 to 600 m are below 5 m/s. Car following is
SUMO's Krauss model (with its default ``sigma`` 0.5 of random dawdling): with the default IDM
every demand tried left the main lanes upstream of the merge free-flowing (the insertion at
the start of the road limits the inflow first) and the slow rows were all in the on-ramp's
queue and at the insertion point. A 300 s warm-up fills the road before the 900 s
recording starts. Vehicle mix, sizes and lane-change model are the defaults.

Measured on seeds 0 1 2 (SUMO 1.28.0, 2 CPU cores)::

    python benchmarks/scale_data.py --out out/scale

    scenes 3 x 900 s at 10 Hz       8,865,856 rows, 7,842 vehicles (2,634 / 2,633 / 2,575)
    speed p5/25/50/75/95            3.8 / 12.8 / 16.7 / 19.0 / 21.6 m/s
    rows below 5 m/s                9.4 %
    lane changes                    20,484 (6,378 vehicles; the merge counts as one)
    rows by type                    cars 83.6 %, trucks 16.4 %
    FCD XML                         1.26 GB (3 files); NGSIM text 0.80 GB; Parquet 179 MB
    wall time                       SUMO 295 s (82-125 s a seed; 150-178 s on a busier
                                    machine), FCD -> tracks 33 s, NGSIM text 10 s,
                                    Parquet 7 s; 6 min in all, 1.9 GB peak RSS

(NGSIM US-101's speeds: 1.5 / 11.8 / 14.1 / 16.7 / 19.3 m/s on the 14 training scenes of
``configs/ngsim.py``.) The same table without the FCD or the NGSIM files::

    cdstraj simulate --config configs/sumo_ngsim_scale.py --seeds 0 1 2 --out scale.parquet
"""

from cdstraj_jax.data.simulate import SimConfig


def get_config() -> SimConfig:
    return SimConfig(
        name="sumo_ngsim_scale",
        duration_s=900.0,
        warmup_s=300.0,
        lanes=6,
        speed_limit_m_s=22.0,
        main_flow_veh_h=8000.0,
        on_ramp_flow_veh_h=2200.0,
        accel_lane_m=80.0,
        car_follow_model="Krauss",
    )
