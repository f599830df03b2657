"""The simulated highway as SUMO plain XML: the network (nodes, edges, connections) and the
demand (vehicle types and Poisson flows) of a :class:`~cdstraj_jax.data.sim_scenario.SimConfig`.

Pure text builders; :func:`cdstraj_jax.data.simulate.simulate` writes them, builds the network
with ``netconvert`` and runs ``sumo``. The ramp lanes carry a lane ``<param key="cdstraj.lane">``
so the reader numbers them as the acceleration/deceleration lane they join (``lanes + 1``), not
as a one-lane road of their own.
"""

from __future__ import annotations

import numpy as np

from cdstraj_jax.data.sim_scenario import SimConfig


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
