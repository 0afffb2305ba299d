"""The fast traffic core's per-step arithmetic, compiled (numba), one loop per rule.

`FastLaps` stepped its rows with a few hundred numpy calls per simulation step on arrays of
~16 rows per lap, so the numpy call overhead (~1 us each), not the arithmetic, was the cost.
These kernels do the same operations element by element, in the same order, so every result
is bitwise the numpy code's: `+ - * /` are IEEE operations either way (numba, like numpy, does
not fuse a multiply and an add unless asked to with fastmath), min and max pick as numpy's do
(`b` on a tie: `minimum` and `maximum`), and the sorted neighbour keys are the same float sums.
The transcendental functions (cos, sin, tan, arcsin, arctan, power) of the dynamics are not
computed here: they stay numpy calls on whole arrays between the kernels, because numpy's own
SIMD versions (on CPUs with AVX-512) are not libm's, and the laps must not depend on which of
the two ran. The one exception, `collision_candidates`, calls libm's cos and sin, as the Python
loop it replaces did through `math`. The IDM terms are `lcbench.env.idm`'s own functions and the
ego's speed rule is `lcbench.env.ego`'s, compiled with the same `jit`.

The stock core (highway-env's objects) stays the reference: tests/test_fast_traffic.py checks
laps of this core against it bitwise.
"""

from __future__ import annotations

import math
import os

import numpy as np

os.environ.setdefault("NUMBA_DISABLE_INTEL_SVML", "1")  # libm's cos and sin, as Python's math
from numba import njit  # noqa: E402

from lcbench.env import idm

jit = njit(cache=True, error_model="numpy")
"""Compiled, with numpy's float semantics (a division by zero is inf, not an exception)."""
_interaction = jit(idm.interaction)


@jit
def minimum(a, b):
    """np.minimum of two non-NaN floats: `b` when they compare equal (0.0 and -0.0), where
    numba's own np.minimum gives `a`."""
    return a if a < b else b


@jit
def maximum(a, b):
    """np.maximum of two non-NaN floats: `b` when they compare equal."""
    return a if a > b else b


@jit
def _clip(a, lo, hi):
    """np.clip with bounds that are not zero (so the sign of a zero never decides)."""
    return minimum(maximum(a, lo), hi)


@jit
def band_lanes(y, lane_width, lanes_count):
    """`lcbench.env.traffic.lane_of` of every row."""
    out = np.empty(len(y), dtype=np.int64)
    for r in range(len(y)):
        band = np.floor(y[r] / lane_width + 0.5)
        out[r] = int(minimum(maximum(band, 0.0), lanes_count - 1.0))
    return out


@jit
def ego_gaps(x, y, v, lap, tlane, length, laps, lane_width, lanes_count):
    """`FastLaps._ego_gaps`: per ego, bumper-to-bumper gap and speed of the nearest traffic car
    ahead in its band or its target lane (first in list order among equals, the lower lane on a
    tie; inf where none)."""
    gap, speed = np.empty(laps), np.empty(laps)
    lanes = band_lanes(y, lane_width, lanes_count)
    n = len(x)
    for k in range(laps):
        best, best_speed = np.inf, np.inf
        band, target = lanes[k], tlane[k]
        for lane in (min(band, target), max(band, target)):
            dmin, first = np.inf, laps
            for r in range(laps, n):
                dx = x[r] - x[k]
                d = dx if (dx > 0 and lap[r] == k and lanes[r] == lane) else np.inf
                if d < dmin:
                    dmin, first = d, r
            if dmin < best:
                best, best_speed = dmin, v[first]
        gap[k], speed[k] = best - length[k], best_speed
    return gap, speed


@jit
def speed_ratio(v, tv, lane, speed_limit):
    """max(v, 0) / max(clip(tv, 0, the lane's limit), 0.01): the base of IDM's free-road term."""
    out = np.empty(len(v))
    for r in range(len(v)):
        target = minimum(maximum(tv[r], 0.0), speed_limit[lane[r]])
        out[r] = maximum(v[r], 0.0) / maximum(target, idm.MIN_GAP)
    return out


@jit
def _sorted_lane_entries(x, y, lap, lane_y, band_half, n_lanes, first_row, key_span):
    """Every (row, lane) with the row's centre in the lane's band, sorted by the float key
    (lap * lanes + lane) * span + x, stably (`FastLaps._neighbours`); rows and groups padded
    with -2 twice at the end, so index m and -1 both answer "none"."""
    n = len(x)
    rows = np.empty(n * n_lanes, dtype=np.int64)
    groups = np.empty(n * n_lanes, dtype=np.int64)
    m = 0
    for r in range(first_row, n):
        for lane in range(n_lanes):
            if abs(y[r] - lane_y[lane]) <= band_half[lane]:
                rows[m], groups[m] = r, lap[r] * n_lanes + lane
                m += 1
    keys = np.empty(m)
    for i in range(m):
        keys[i] = groups[i] * key_span + x[rows[i]]
    order = np.argsort(keys, kind="mergesort")
    skeys = keys[order]
    srows = np.full(m + 2, -2, dtype=np.int64)
    sgroups = np.full(m + 2, -2, dtype=np.int64)
    for i in range(m):
        srows[i], sgroups[i] = rows[order[i]], groups[order[i]]
    return skeys, srows, sgroups


@jit
def _neighbours(skeys, srows, sgroups, x, lap, n_lanes, key_span, row, lane):
    """Front and rear row (-1: none) of `row` on `lane`, as highway-env's neighbour_vehicles."""
    group = lap[row] * n_lanes + lane
    pos = np.searchsorted(skeys, group * key_span + x[row])
    fpos = pos + 1 if srows[pos] == row else pos
    front = srows[fpos] if sgroups[fpos] == group else -1
    rear = srows[pos - 1] if sgroups[pos - 1] == group else -1
    return front, rear


@jit
def _acc(e, f, d, x, v, vx, vy, c, s, free, didx):
    """IDMVehicle.acceleration of row e behind row f (-1: none), with the exponent of row d
    (the vehicle doing the computing); 0 where e is -1 (no one behind)."""
    if e < 0:
        return 0.0
    if f < 0:
        return free[e, didx[d]] - 0.0
    gap = maximum(x[f] - x[e], idm.MIN_GAP)
    dv = (vx[e] - vx[f]) * c[e] + (vy[e] - vy[f]) * s[e]
    return free[e, didx[d]] - _interaction(v[e], dv, gap)


@jit
def decide(
    x, y, v, c, s, free, didx, lane, tlane, timer, lap, active, wreck, lane_y, lane_width,
    band_half, constants, flags,
):  # fmt: skip
    """`FastLaps.decide`: IDMVehicle.act of every traffic row, the rows of inactive laps left
    as they are. Updates `tlane` and `timer` in place; returns the traffic rows' clipped
    acceleration commands.

    constants: laps, lanes, key span, change delay, politeness, min gain, max braking,
    ACC_MAX, x0, lane length + vehicle length; flags: sees_ego, struck_stay."""
    laps, n_lanes, key_span = int(constants[0]), int(constants[1]), constants[2]
    change_delay, politeness, min_gain = constants[3], constants[4], constants[5]
    max_braking, acc_max, x0, s_max = constants[6], constants[7], constants[8], constants[9]
    sees_ego, struck_stay = flags[0], flags[1]
    n = len(x)
    nt = n - laps
    vx, vy = v * c, v * s
    skeys, srows, sgroups = _sorted_lane_entries(
        x, y, lap, lane_y, band_half, n_lanes, 0 if sees_ego else laps, key_span
    )
    pre = tlane.copy()
    post = tlane.copy()
    final = np.empty(nt)
    own_front = np.empty(n, dtype=np.int64)
    own_rear = np.empty(n, dtype=np.int64)
    for r in range(laps, n):
        own_front[r], own_rear[r] = _neighbours(
            skeys, srows, sgroups, x, lap, n_lanes, key_span, r, lane[r]
        )
        final[r - laps] = _acc(r, own_front[r], r, x, v, vx, vy, c, s, free, didx)

    # MOBIL for the rows whose timer fired (the right side wins when both qualify)
    changer_acc = np.full(n, np.nan)
    for r in range(laps, n):
        if lane[r] != pre[r] or not timer[r] > change_delay or not active[lap[r]]:
            continue
        if struck_stay and wreck[r]:
            continue
        own = final[r - laps]
        chosen, chosen_acc = -1, 0.0
        for side in (lane[r] - 1, lane[r] + 1):
            if not 0 <= side < n_lanes:
                continue
            s_local = x[r] - x0
            if not (abs(y[r] - lane_y[side]) <= 2 * lane_width[side] and 0 <= s_local < s_max):
                continue  # is_reachable_from
            if abs(v[r]) < 1:
                continue
            front, rear = _neighbours(skeys, srows, sgroups, x, lap, n_lanes, key_span, r, side)
            nfa = _acc(rear, front, r, x, v, vx, vy, c, s, free, didx)
            nfpa = _acc(rear, r, r, x, v, vx, vy, c, s, free, didx)
            spa = _acc(r, front, r, x, v, vx, vy, c, s, free, didx)
            if nfpa < -max_braking:
                continue
            jerk = spa - own
            if politeness != 0:
                ofa = _acc(own_rear[r], r, r, x, v, vx, vy, c, s, free, didx)  # behind me now
                ofpa = _acc(own_rear[r], own_front[r], r, x, v, vx, vy, c, s, free, didx)
                jerk = jerk + politeness * (nfpa - nfa + ofpa - ofa)
            if jerk < min_gain:
                continue
            chosen, chosen_acc = side, spa
        if chosen >= 0:
            post[r] = chosen
            changer_acc[r] = chosen_acc
        timer[r] = 0.0

    # the abort rule, in list order, then the min with the target lane's leader while changing
    for r in range(laps, n):
        if lane[r] == pre[r] or not active[lap[r]] or (struck_stay and wreck[r]):
            continue
        mine, ve = pre[r], v[r]
        for col in range(n):
            if col == r or lane[col] == mine or lap[col] != lap[r]:
                continue
            if not sees_ego and col < laps:
                continue
            d = x[col] - x[r]
            dv = (vx[r] - vx[col]) * c[r] + (vy[r] - vy[col]) * s[r]
            d_star = idm.DISTANCE_WANTED + ve * idm.TIME_WANTED + ve * dv / idm.SQRT_AB2
            effective = post[col] if col < r else pre[col]
            if 0 < d < d_star and effective == mine:
                post[r] = lane[r]
                break
        if post[r] != lane[r]:
            front, _ = _neighbours(skeys, srows, sgroups, x, lap, n_lanes, key_span, r, pre[r])
            target_acc = _acc(r, front, r, x, v, vx, vy, c, s, free, didx)
            final[r - laps] = minimum(final[r - laps], target_acc)
    for r in range(laps, n):
        if changer_acc[r] < final[r - laps]:
            final[r - laps] = changer_acc[r]
        final[r - laps] = _clip(final[r - laps], -acc_max, acc_max)
    tlane[:] = post
    return final


@jit
def steering_lateral(y, v, tlane, lane_y, kp_lateral):
    """not_zero(v), and the argument of ControlledVehicle.steering_control's first arcsin
    (the heading command towards the target lane's centre), clipped."""
    v_nz, out = np.empty(len(y)), np.empty(len(y))
    for r in range(len(y)):
        speed = v[r]
        if not abs(speed) > 1e-2:
            speed = 1e-2 if speed >= 0 else -1e-2
        v_nz[r] = speed
        lateral = y[r] - lane_y[tlane[r]]
        out[r] = _clip(-kp_lateral * lateral / speed, -1.0, 1.0)
    return v_nz, out


@jit
def steering_heading(heading_command, h, v_nz, half_length, lane_heading, kp_heading):
    """The argument of the second arcsin (the slip angle for the heading rate), clipped."""
    out = np.empty(len(h))
    for r in range(len(h)):
        heading_ref = lane_heading + _clip(heading_command[r], -np.pi / 4, np.pi / 4)
        rate = kp_heading * (((heading_ref - h[r]) + np.pi) % (2 * np.pi) - np.pi)
        out[r] = _clip(half_length[r] / v_nz[r] * rate, -1.0, 1.0)
    return out


@jit
def clip_steering(steering, max_steering, wreck, struck_stay):
    """The steering clip, in place; a crashed car's steering is 0 (Vehicle.clip_actions)."""
    for r in range(len(steering)):
        steering[r] = _clip(steering[r], -max_steering, max_steering)
        if struck_stay and wreck[r]:
            steering[r] = 0.0
    return steering


@jit
def clip_actions(acceleration, v, wreck, struck_stay, max_speed, min_speed):
    """Vehicle.clip_actions' acceleration: a crashed car brakes to a stop; speed limits."""
    for r in range(len(v)):
        if struck_stay and wreck[r]:
            acceleration[r] = -1.0 * v[r]
    for r in range(len(v)):
        if v[r] > max_speed:
            acceleration[r] = minimum(acceleration[r], 1.0 * (max_speed - v[r]))
        elif v[r] < min_speed:
            acceleration[r] = maximum(acceleration[r], 1.0 * (min_speed - v[r]))


@jit
def integrate(x, y, h, v, timer, lane, cos_course, sin_course, sin_beta, acceleration, half_length,
              step, active, lap, pending, ix, iy, lane_y):  # fmt: skip
    """Vehicle.step's bicycle model after its transcendental functions, a pending impact's
    shift, IDMVehicle.step's timer and the closest lane (first on ties), for the rows of
    `active` laps; the others step by 0 s (so they stay where they are)."""
    for r in range(len(x)):
        moving = active[lap[r]]
        speed, dt = v[r], step if moving else 0.0
        x[r] += speed * cos_course[r] * dt
        y[r] += speed * sin_course[r] * dt
        if pending[r] and moving:
            x[r] += ix[r]
            y[r] += iy[r]
        h[r] += speed * sin_beta[r] / half_length[r] * dt
        v[r] += acceleration[r] * dt
        timer[r] += dt
        best, best_lane = np.inf, 0
        for k in range(len(lane_y)):
            d = abs(y[r] - lane_y[k])
            if d < best:
                best, best_lane = d, k
        lane[r] = best_lane


@jit
def laps_to_resolve(x, lap, lo, hi, ego_crashed, missing, active):
    """The active laps whose ego crashed, that miss a car, or with a traffic car outside
    [lo, hi] m of their ego (rows 0..K-1 are the egos)."""
    laps = len(active)
    busy = np.zeros(laps, dtype=np.bool_)
    for k in range(laps):
        busy[k] = ego_crashed[k] or missing[k] > 0
    for r in range(laps, len(x)):
        gap = x[r] - x[lap[r]]
        if gap < lo or gap > hi:
            busy[lap[r]] = True
    for k in range(laps):
        busy[k] = busy[k] and active[k]
    return busy


@jit
def collision_candidates(x, y, h, v, lap, diag, length, width, active, dt, laps, box, box_m):
    """`FastLaps._collide`'s pre-checks of the pairs (a < b) of rows of the same active lap, in
    list order: (a, b, kind) of each pair left, kind 1 a box contact of the published code's
    box (ego a), kind 0 a pair near contact for highway-env's polygon test.

    A |dx| bound first, then highway-env's circle pre-check (with the first vehicle's speed),
    then a cheap exact exclusion: the first vehicle's lateral axis is one of the separating-axis
    test's own, so a pair it separates with room to spare neither intersects nor will."""
    n = len(x)
    max_diag, max_speed = 0.0, 0.0
    for r in range(n):
        max_diag = max(max_diag, diag[r])
        max_speed = max(max_speed, abs(v[r]))
    reach = max_diag + max_speed * dt
    out_a, out_b, out_kind = [], [], []
    for a in range(n):
        if not active[lap[a]]:
            continue
        for b in range(a + 1, n):
            if lap[b] != lap[a] or not abs(x[b] - x[a]) <= reach:
                continue
            dx, dy = x[b] - x[a], y[b] - y[a]
            if box and a < laps:
                if abs(dx) < box_m[0] and abs(dy) < box_m[1]:
                    out_a.append(a)
                    out_b.append(b)
                    out_kind.append(1)
                continue
            if math.sqrt(dx * dx + dy * dy) > (diag[a] + diag[b]) / 2 + v[a] * dt:
                continue
            ca, sa, cb, sb = math.cos(h[a]), math.sin(h[a]), math.cos(h[b]), math.sin(h[b])
            va, vb = v[a] * dt, v[b] * dt
            sep = abs(ca * dy - sa * dx)
            ext = (
                width[a] / 2
                + length[b] / 2 * abs(sb * ca - cb * sa)
                + width[b] / 2 * abs(cb * ca + sb * sa)
            )
            closing = abs(ca * (va * sa - vb * sb) - sa * (va * ca - vb * cb))
            if sep - ext - closing > 1e-6:
                continue
            out_a.append(a)
            out_b.append(b)
            out_kind.append(0)
    return out_a, out_b, out_kind
