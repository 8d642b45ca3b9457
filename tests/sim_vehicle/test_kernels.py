"""The compiled ground truth against the plain forms it replaces: bit for bit, or shapely."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from sim_vehicle.dynamics import Limits, limit_norm, step_velocity_tracking


def _reference_step(pos, vel, v_cmd, dt, limits):
    """The vectorised numpy step the compiled one replaced (the module docstring's equations)."""
    target = v_cmd.copy()
    target[:, :2] = limit_norm(target[:, :2], limits.v_max)
    target[:, 2] = np.clip(target[:, 2], -limits.v_down, limits.v_up)
    new_vel = vel + limit_norm(target - vel, limits.a_max * dt)
    new_vel[:, :2] = limit_norm(new_vel[:, :2], limits.v_max)
    new_vel[:, 2] = np.clip(new_vel[:, 2], -limits.v_down, limits.v_up)
    new_pos = pos + new_vel * dt
    grounded = new_pos[:, 2] <= 0.0
    new_pos[grounded, 2] = 0.0
    new_vel[grounded, 2] = np.maximum(new_vel[grounded, 2], 0.0)
    return new_pos, new_vel


_values = st.one_of(
    st.floats(-20, 20, allow_nan=False),
    st.sampled_from([0.0, -0.0, 1e-13, -1e-13, 2.5, -0.7, 1.0]),
)


@settings(max_examples=300, deadline=None)
@given(
    state=hnp.arrays(np.float64, st.tuples(st.integers(1, 12), st.just(9)), elements=_values),
    dt=st.sampled_from([0.1, 0.02, 0.05, 1.0]),
)
def test_velocity_tracking_is_bit_for_bit_the_numpy_step(state, dt):
    pos, vel, cmd = state[:, :3].copy(), state[:, 3:6].copy(), state[:, 6:].copy()
    pos[::2, 2] = np.abs(pos[::2, 2]) * 0.01  # some vehicles at or near the floor
    limits = Limits(2.5, 3.0, 1.0, 0.7)
    want_p, want_v = _reference_step(pos, vel, cmd, dt, limits)
    got_p, got_v = step_velocity_tracking(pos, vel, cmd, dt, limits)
    assert got_p.tobytes() == want_p.tobytes()
    assert got_v.tobytes() == want_v.tobytes()


def test_velocity_tracking_takes_strided_views_and_leaves_inputs_alone():
    rng = np.random.default_rng(3)
    big = rng.normal(0, 3, (20, 6))
    pos, vel = big[:, :3], big[:, 3:]  # not contiguous
    cmd = rng.normal(0, 4, (20, 3))
    before = big.copy()
    limits = Limits(2.0, 2.0, 1.0, 0.5)
    want = _reference_step(pos, vel, cmd, 0.1, limits)
    got = step_velocity_tracking(pos, vel, cmd, 0.1, limits)
    assert all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
    assert np.array_equal(big, before)
