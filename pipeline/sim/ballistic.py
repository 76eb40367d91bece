"""Bullet's step of a free rigid body, replayed in numpy for many bodies at once.

A dropped sphere spends about half of its trial in free fall: no contact, no constraint,
nothing but gravity, damping and Bullet's integrator. `free_fall` advances N such bodies by
their own numbers of steps with the operations Bullet 3.2 (double precision, as pybullet is
built) performs in a step of a btRigidBody that touches nothing, in the same order, so the
state it returns is bit for bit the one pybullet reaches by stepping (tests/sim/test_ballistic.py
compares them on every component of thousands of random releases). One step:

  damping     v *= (1 - linear_damping)^dt,  w *= (1 - angular_damping)^dt
              (btRigidBody::applyDamping, before the solver)
  solver      v += (F_gravity * inv_mass) * dt with F_gravity = g * (1 / inv_mass);
              w += the implicit gyroscopic impulse (computeGyroscopicImpulseImplicit_Body:
              one Newton step in body coordinates, rotated back), as the constraint solver
              writes a body back (initSolverBody, convertBodies, writeBackBodies)
  integrate   x += v * dt; q = normalize(dq(w, dt) * q) with the exponential map and its
              Taylor branch below 0.001 rad/s (btTransformUtil::integrateTransform); the
              basis is stored as a matrix (setRotation) and read back as a quaternion
              (getRotation), which is what the next step and pybullet's queries see.

Elementwise numpy arithmetic on float64 is IEEE-exact like C's; sin and cos are checked
once against the C library's (`math`) and computed with it if numpy's differ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_EPS = 2.220446049250313e-16  # SIMD_EPSILON in double precision (DBL_EPSILON)
_ANGULAR_MOTION_THRESHOLD = 0.5 * (math.pi * 0.5)


@dataclass(frozen=True)
class BodyState:
    """States of N bodies: position (N, 3), quaternion xyzw (N, 4) as pybullet returns and
    takes it, linear and angular velocity (N, 3)."""

    position: np.ndarray
    orientation: np.ndarray
    linear: np.ndarray
    angular: np.ndarray


def _numpy_trig_is_libm() -> bool:
    x = np.random.default_rng(0).uniform(0.0, 3.0, 4096)
    return bool(
        np.array_equal(np.sin(x), np.array([math.sin(v) for v in x]))
        and np.array_equal(np.cos(x), np.array([math.cos(v) for v in x]))
    )


_TRIG: tuple | None = None


def _trig():
    global _TRIG
    if _TRIG is None:
        if _numpy_trig_is_libm():
            _TRIG = (np.sin, np.cos)
        else:
            _TRIG = (np.frompyfunc(math.sin, 1, 1), np.frompyfunc(math.cos, 1, 1))
    return _TRIG


def _set_rotation(x, y, z, w):
    """btMatrix3x3::setRotation: the basis rows of quaternions (x, y, z, w)."""
    d = x * x + y * y + z * z + w * w
    s = 2.0 / d
    xs, ys, zs = x * s, y * s, z * s
    wx, wy, wz = w * xs, w * ys, w * zs
    xx, xy, xz = x * xs, x * ys, x * zs
    yy, yz, zz = y * ys, y * zs, z * zs
    return [
        [1.0 - (yy + zz), xy - wz, xz + wy],
        [xy + wz, 1.0 - (xx + zz), yz - wx],
        [xz - wy, yz + wx, 1.0 - (xx + yy)],
    ]


def _get_rotation(m):
    """btMatrix3x3::getRotation for arrays of matrices (both of its branches, per element)."""
    m00, m11, m22 = m[0][0], m[1][1], m[2][2]
    trace = m00 + m11 + m22
    pos = trace > 0.0
    if pos.all():  # the usual case: one branch for every body, no masks
        s = np.sqrt(trace + 1.0)
        w = s * 0.5
        s = 0.5 / s
        return [(m[2][1] - m[1][2]) * s, (m[0][2] - m[2][0]) * s, (m[1][0] - m[0][1]) * s, w]
    n = trace.shape[0]
    out = [np.empty(n) for _ in range(4)]
    if pos.any():
        s = np.sqrt(trace[pos] + 1.0)
        out[3][pos] = s * 0.5
        s = 0.5 / s
        out[0][pos] = (m[2][1][pos] - m[1][2][pos]) * s
        out[1][pos] = (m[0][2][pos] - m[2][0][pos]) * s
        out[2][pos] = (m[1][0][pos] - m[0][1][pos]) * s
    if not pos.all():
        i_of = np.where(m00 < m11, np.where(m11 < m22, 2, 1), np.where(m00 < m22, 2, 0))
        for i in range(3):
            sel = ~pos & (i_of == i)
            if not sel.any():
                continue
            j, k = (i + 1) % 3, (i + 2) % 3
            s = np.sqrt(m[i][i][sel] - m[j][j][sel] - m[k][k][sel] + 1.0)
            out[i][sel] = s * 0.5
            s = 0.5 / s
            out[3][sel] = (m[k][j][sel] - m[j][k][sel]) * s
            out[j][sel] = (m[j][i][sel] + m[i][j][sel]) * s
            out[k][sel] = (m[k][i][sel] + m[i][k][sel]) * s
    return out


def _quat_rotate(q, v):
    """quatRotate(q, v) = (q * v) * q^-1, Bullet's operator order."""
    qx, qy, qz, qw = q
    vx, vy, vz = v
    # btQuaternion * btVector3
    ax = qw * vx + qy * vz - qz * vy
    ay = qw * vy + qz * vx - qx * vz
    az = qw * vz + qx * vy - qy * vx
    aw = -qx * vx - qy * vy - qz * vz
    # *= inverse (-qx, -qy, -qz, qw)
    bx, by, bz, bw = -qx, -qy, -qz, qw
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by + ay * bw + az * bx - ax * bz,
        aw * bz + az * bw + ax * by - ay * bx,
    )


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _gyroscopic(q, omega, inertia, step):
    """btRigidBody::computeGyroscopicImpulseImplicit_Body (diagonal local inertia) of bodies
    whose basis reads back as the quaternions `q` (getRotation)."""
    qi = (-q[0], -q[1], -q[2], q[3])
    ob = _quat_rotate(qi, omega)
    ix, iy, iz = inertia
    zero = 0.0
    # Ib * omegab (row dot products of the diagonal matrix)
    ibo = (ix * ob[0] + zero * ob[1] + zero * ob[2],
           zero * ob[0] + iy * ob[1] + zero * ob[2],
           zero * ob[0] + zero * ob[1] + iz * ob[2])
    c = _cross(ob, ibo)
    f = (step * c[0], step * c[1], step * c[2])
    s0 = ((zero, -ob[2], ob[1]), (ob[2], zero, -ob[0]), (-ob[1], ob[0], zero))
    om = ibo
    s1 = ((zero, -om[2], om[1]), (om[2], zero, -om[0]), (-om[1], om[0], zero))
    ib = ((ix, zero, zero), (zero, iy, zero), (zero, zero, iz))
    # skew0 * Ib: element (r, c) = Ib[0][c]*s0[r][0] + Ib[1][c]*s0[r][1] + Ib[2][c]*s0[r][2]
    j = [[ib[r][cc] + ((ib[0][cc] * s0[r][0] + ib[1][cc] * s0[r][1] + ib[2][cc] * s0[r][2]) - s1[r][cc]) * step
          for cc in range(3)] for r in range(3)]
    col1 = (j[0][0], j[1][0], j[2][0])
    col2 = (j[0][1], j[1][1], j[2][1])
    col3 = (j[0][2], j[1][2], j[2][2])
    det = _dot(col1, _cross(col2, col3))
    det = np.where(np.abs(det) > _EPS, 1.0 / det, det)
    od = (det * _dot(f, _cross(col2, col3)), det * _dot(col1, _cross(f, col3)), det * _dot(col1, _cross(col2, f)))
    ob2 = (ob[0] - od[0], ob[1] - od[1], ob[2] - od[2])
    o2 = _quat_rotate(q, ob2)
    return (o2[0] - omega[0], o2[1] - omega[1], o2[2] - omega[2])


def free_fall(
    state: BodyState,
    steps: np.ndarray,
    *,
    time_step: float,
    gravity: float,
    inv_mass: float,
    inertia: tuple[float, float, float],
    linear_damping: float,
    angular_damping: float,
) -> BodyState:
    """Each body i of `state` advanced by steps[i] Bullet steps of free flight.

    `inv_mass` and `inertia` are Bullet's (1 / mass as pybullet stores it, the local inertia
    diagonal pybullet's getDynamicsInfo reports); the bodies must touch nothing for those
    steps (the caller's guarantee: the state is pybullet's only while no contact exists).
    """
    steps = np.asarray(steps, dtype=np.int64)
    n = len(steps)
    x = [state.position[:, i].astype(np.float64) for i in range(3)]
    v = [state.linear[:, i].astype(np.float64) for i in range(3)]
    w = [state.angular[:, i].astype(np.float64) for i in range(3)]
    q0 = [state.orientation[:, i].astype(np.float64) for i in range(4)]
    m = _set_rotation(*q0)
    quat = [c.copy() for c in q0]
    dt = float(time_step)
    fl = math.pow(1.0 - linear_damping, dt)
    fa = math.pow(1.0 - angular_damping, dt)
    grav = (0.0 * (1.0 / inv_mass), 0.0 * (1.0 / inv_mass), -gravity * (1.0 / inv_mass))
    ext = tuple(g * inv_mass * dt for g in grav)
    sin, cos = _trig()
    out = BodyState(
        position=np.array(state.position, dtype=np.float64, copy=True),
        orientation=np.array(state.orientation, dtype=np.float64, copy=True),
        linear=np.array(state.linear, dtype=np.float64, copy=True),
        angular=np.array(state.angular, dtype=np.float64, copy=True),
    )
    for s in range(1, int(steps.max(initial=0)) + 1):
        # damping, then the solver's write-back: gravity's impulse and the gyroscopic one
        vd = [c * fl for c in v]
        wd = [c * fa for c in w]
        # the basis as a quaternion: what the solver and the integrator both read this step
        o = _get_rotation(m)
        gf = _gyroscopic(o, wd, inertia, dt)
        v = [vd[i] + ext[i] for i in range(3)]
        w = [wd[i] + gf[i] for i in range(3)]
        # integrateTransform
        x = [x[i] + v[i] * dt for i in range(3)]
        a2 = _dot(w, w)
        ang = np.sqrt(a2)
        if not (a2 > _EPS).all():
            ang = np.where(a2 > _EPS, ang, 0.0)
        fast = ang * dt > _ANGULAR_MOTION_THRESHOLD
        if fast.any():
            ang = np.where(fast, _ANGULAR_MOTION_THRESHOLD / dt, ang)
        small = ang < 0.001
        if not small.any():
            k = np.asarray(sin(0.5 * ang * dt), dtype=np.float64) / ang
        else:
            k = np.empty(n)
            a = ang[small]
            k[small] = 0.5 * dt - (dt * dt * dt) * 0.020833333333 * a * a
            if not small.all():
                a = ang[~small]
                k[~small] = np.asarray(sin(0.5 * a * dt), dtype=np.float64) / a
        ax, ay, az = w[0] * k, w[1] * k, w[2] * k
        aw = np.asarray(cos(ang * dt * 0.5), dtype=np.float64)
        px = aw * o[0] + ax * o[3] + ay * o[2] - az * o[1]
        py = aw * o[1] + ay * o[3] + az * o[0] - ax * o[2]
        pz = aw * o[2] + az * o[3] + ax * o[1] - ay * o[0]
        pw = aw * o[3] - ax * o[0] - ay * o[1] - az * o[2]
        l2 = px * px + py * py + pz * pz + pw * pw
        ok = l2 > _EPS
        if ok.all():
            inv = 1.0 / np.sqrt(l2)
            px, py, pz, pw = px * inv, py * inv, pz * inv, pw * inv
        else:
            inv = np.where(ok, 1.0 / np.sqrt(np.where(ok, l2, 1.0)), 1.0)
            px, py, pz, pw = (np.where(ok, c * inv, c) for c in (px, py, pz, pw))
        l2 = px * px + py * py + pz * pz + pw * pw
        keep = l2 > _EPS
        new_m = _set_rotation(px, py, pz, pw)
        if keep.all():
            m, quat = new_m, [px, py, pz, pw]
        else:
            m = [[np.where(keep, new_m[r][c], m[r][c]) for c in range(3)] for r in range(3)]
            quat = [np.where(keep, c, old) for c, old in zip((px, py, pz, pw), quat)]
        done = steps == s
        if done.any():
            out.position[done] = np.column_stack(x)[done]
            out.orientation[done] = np.column_stack(quat)[done]
            out.linear[done] = np.column_stack(v)[done]
            out.angular[done] = np.column_stack(w)[done]
    return out


def reported_orientation(orientation: np.ndarray) -> np.ndarray:
    """The quaternions pybullet reports for bodies whose basis was set from `orientation`
    (setRotation, then getRotation): what a pose query returns."""
    q = [orientation[:, i].astype(np.float64) for i in range(4)]
    return np.column_stack(_get_rotation(_set_rotation(*q)))
