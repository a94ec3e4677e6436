"""The cost-map planner (thesis 4.1-4.3) written the obvious way: every term over the full grid
in float64 (``agent.control.controller.cost_terms``), summed (eq. 4.14), then the waypoint, the
local gradient and the input as the thesis states them. ``agent.control.controller.plan`` (a
float32 separable product) agrees with it within ``fast_tolerance``."""

import numpy as np

from agent.control import controller as C
from agent.control.route import next_point
from common.motion import clamp_input


def plan_naive(own: C.Own, peers, targets, maps: C.Maps, cfg: C.PlanConfig, *, want_cost_map: bool = False,
               workspace=None) -> C.Plan:
    """:func:`agent.control.controller.plan`'s result from the float64 map (``workspace`` is
    accepted and ignored, so that this can stand in for ``plan``)."""
    grid, gains, limits = maps.grid, cfg.gains, own.limits
    cost = C.local_cost(C.cost_terms(own, peers, targets, maps, cfg), cfg.weights)
    state = np.asarray(own.state, dtype=float)
    # waypoint: the eligible cell of least cost, the first in row-major order
    i, j = divmod(int(np.argmin(np.where(maps.base.eligible, cost, np.inf))), grid.nx)
    wp = np.array([grid.x_centers_m[j], grid.y_centers_m[i]])
    # grad J: mean of np.gradient over the cells within v_max dt of the predicted position
    u_last = np.zeros(2) if own.last_u_mps2 is None else own.last_u_mps2
    pos = C.predict_own(state, u_last, gains.horizon_s, cfg.dt_s, limits)[:2]
    grad = np.zeros(2)
    r = limits.max_speed_mps * cfg.dt_s
    if grid.contains(pos[0], pos[1]):
        rows, cols = grid.window(pos[0] - r, pos[0] + r, pos[1] - r, pos[1] + r)
        win = cost[rows, cols]
        if win.shape[0] >= 2 and win.shape[1] >= 2:
            gy, gx = np.gradient(win, grid.dy_m, grid.dx_m)
            grad = np.array([gx.mean(), gy.mean()])
    # v_wp (eq. 4.2): the velocity of the target attracting most at the waypoint, within 2 sigma
    v_wp = np.zeros(2)
    blobs = [C.predict_target(x, p, grid, gains.horizon_s, cfg.dt_s, cfg.target_accel_sigma_mps2,
                              amplitude_rule=gains.target_amplitude,
                              tracked_sigma_m=C.tracked_sigma(cfg.camera_half_width_m, gains.tracked_sigma_fraction))
             for x, p in targets]
    if gains.velocity_feedforward:
        best = -1.0
        for b in blobs:
            m2 = float(np.sum(((wp - b.position_m) / b.sigma_m) ** 2))
            pull = b.amplitude * np.exp(-0.5 * m2)
            if m2 <= C.FEEDFORWARD_SIGMAS ** 2 and pull > best:
                best, v_wp = pull, np.array(b.velocity_mps)
    steer = wp if maps.route is None else next_point(maps.route, state[:2], wp)
    if np.any(steer != wp):
        v_wp = np.zeros(2)
    r_, v = state[:2], state[2:]
    if gains.velocity_feedforward:
        # u_wp = K (r_wp - r + K_vel (v_wp - v))  (4.2)
        u_wp = gains.feedback_gain * (steer - r_ + gains.velocity_gain * (v_wp - v))
    else:
        # u_wp = K (r_wp - r - K_vel v)  (4.1)
        u_wp = gains.feedback_gain * (steer - r_ - gains.velocity_gain * v)
    # u = u_wp - K_grad grad J (4.3, 4.4), clamped
    u = clamp_input(u_wp - gains.gradient_gain * grad, limits.max_accel_mps2)
    targets_mean = float(np.mean(C.target_attraction(grid, blobs))) if blobs else 0.0
    return C.Plan(waypoint_m=wp, u_mps2=u, cost_map=cost if want_cost_map else None, gradient=grad,
                  waypoint_velocity_mps=v_wp, targets_mean=targets_mean, steer_m=steer)
