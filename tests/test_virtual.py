import numpy as np
import pytest
import scipy.signal

from controller.virtual import VirtualSubstructure

M1, D1, K1 = 0.1, 0.05, 1000.0  # Table 1, virtual component


def analytic_1dof(m, d, k, q0, v0, force, t):
    """Closed-form response of m q'' + d q' + k q = force (constant), underdamped."""
    wn = np.sqrt(k / m)
    zeta = d / (2.0 * np.sqrt(k * m))
    wd = wn * np.sqrt(1.0 - zeta ** 2)
    qs = force / k
    a = q0 - qs
    b = (v0 + zeta * wn * a) / wd
    e = np.exp(-zeta * wn * t)
    q = qs + e * (a * np.cos(wd * t) + b * np.sin(wd * t))
    v = e * ((-zeta * wn * a + wd * b) * np.cos(wd * t) + (-zeta * wn * b - wd * a) * np.sin(wd * t))
    return q, v


@pytest.mark.parametrize("as_array", [False, True])
def test_zoh_exact_1dof_step_and_free(as_array):
    dt = 1e-4
    vs = VirtualSubstructure(M1, D1, K1, 1.0, dt, x0=[1e-3, 0.02])
    assert vs.n_dof == 1 and vs.n_iface == 1
    n = 3000
    t = np.arange(1, n + 1) * dt
    # free response, then f_b + f_ext = 3 N held constant (exact for ZOH)
    q, v = analytic_1dof(M1, D1, K1, 1e-3, 0.02, 0.0, t)
    out = np.empty((n, 2))
    for i in range(n):
        vs.step(np.zeros(1) if as_array else 0.0, None)
        out[i] = vs.x
    np.testing.assert_allclose(out[:, 0], q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out[:, 1], v, rtol=0, atol=1e-10)

    vs.reset([0.0, 0.0])
    q, v = analytic_1dof(M1, D1, K1, 0.0, 0.0, 3.0, t)
    for i in range(n):
        if as_array:
            vs.step(np.array([1.0]), np.array([2.0]))
        else:
            vs.step(1.0, 2.0)
        out[i] = vs.x
    np.testing.assert_allclose(out[:, 0], q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out[:, 1], v, rtol=0, atol=1e-10)
    np.testing.assert_allclose(vs.y, [out[-1, 0]], rtol=1e-15)
    np.testing.assert_allclose(vs.ydot, [out[-1, 1]], rtol=1e-15)


def chain(n, m=0.1, d=0.05, k=1000.0):
    """Fixed-free chain of n masses."""
    M = m * np.eye(n)
    K = np.zeros((n, n))
    D = np.zeros((n, n))
    for i in range(n):
        K[i, i] += k
        D[i, i] += d
        if i + 1 < n:
            K[i, i] += k
            K[i, i + 1] -= k
            K[i + 1, i] -= k
            D[i, i] += d
            D[i, i + 1] -= d
            D[i + 1, i] -= d
    return M, D, K


def test_multi_dof_chain_matches_lsim():
    n = 3
    M, D, K = chain(n)
    M[1, 1] = 0.3
    G = np.array([[0.0, 0.0, 1.0], [0.5, 0.5, 0.0]])  # two interface rows
    dt = 2e-4
    rng = np.random.default_rng(0)
    steps = 500
    fb = rng.normal(size=(steps, 2))
    fe = rng.normal(size=(steps, n))
    x0 = rng.normal(size=2 * n) * 1e-3
    vs = VirtualSubstructure(M, D, K, G, dt, x0=x0)
    assert vs.n_iface == 2
    ys = np.empty((steps + 1, 2))
    xs = np.empty((steps + 1, 2 * n))
    xs[0] = vs.x
    ys[0] = vs.y
    for i in range(steps):
        vs.step(fb[i], fe[i])
        xs[i + 1] = vs.x
        ys[i + 1] = vs.y
    # independent continuous model, simulated by scipy with a zero-order hold
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ K, -Minv @ D]])
    B = np.vstack([np.zeros((n, 2 + n)), np.hstack([Minv @ G.T, Minv])])
    C = np.hstack([G, np.zeros((2, n))])
    t = np.arange(steps + 1) * dt
    u = np.vstack([np.hstack([fb, fe]), np.zeros((1, 2 + n))])
    _, y_ref, x_ref = scipy.signal.lsim((A, B, C, np.zeros((2, 2 + n))), u, t, X0=x0, interp=False)
    scale = np.abs(x_ref).max(axis=0)
    np.testing.assert_allclose(xs / scale, x_ref / scale, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ys, y_ref, rtol=0, atol=1e-9 * np.abs(y_ref).max())
    # and the discrete matrices agree with cont2discrete
    Ad, Bd, *_ = scipy.signal.cont2discrete((A, B, C, np.zeros((2, 2 + n))), dt, method="zoh")
    np.testing.assert_allclose(vs.Ad, Ad, rtol=0, atol=1e-12)
    np.testing.assert_allclose(vs.Bd, Bd, rtol=0, atol=1e-15)


def energy(vs, x):
    n = vs.n_dof
    q, v = x[:n], x[n:]
    return 0.5 * v @ vs.M @ v + 0.5 * q @ vs.K @ q


def test_energy_decays_with_damping_and_is_conserved_without():
    M, D, K = chain(3)
    x0 = np.array([1e-3, -2e-3, 5e-4, 0.0, 0.1, 0.0])
    vs = VirtualSubstructure(M, D, K, np.eye(3)[2:], 1e-4, x0=x0)
    e = [energy(vs, vs.x)]
    for _ in range(20000):
        vs.step(0.0)
        e.append(energy(vs, vs.x))
    e = np.array(e)
    assert np.all(np.diff(e) <= 1e-15 * e[0])
    assert e[-1] < 0.5 * e[0]

    vs0 = VirtualSubstructure(M, np.zeros((3, 3)), K, np.eye(3)[2:], 1e-4, x0=x0)
    e0 = energy(vs0, vs0.x)
    for _ in range(20000):
        vs0.step(0.0)
    assert abs(energy(vs0, vs0.x) - e0) < 1e-9 * e0


def test_natural_frequencies():
    vs = VirtualSubstructure(M1, D1, K1, 1.0, 1e-4)
    np.testing.assert_allclose(vs.natural_frequencies(), [100.0], rtol=1e-14)
    n, m, k = 4, 0.2, 500.0
    M, D, K = chain(n, m=m, k=k)
    vs = VirtualSubstructure(M, D, K, np.eye(n)[-1:], 1e-4)
    j = np.arange(1, n + 1)
    expected = 2.0 * np.sqrt(k / m) * np.sin((2 * j - 1) * np.pi / (2 * (2 * n + 1)))
    np.testing.assert_allclose(vs.natural_frequencies(), expected, rtol=1e-12)


def test_interface_force_enters_through_g_transpose():
    M, D, K = chain(3)
    G = np.array([[0.0, 1.0, 0.0]])
    a = VirtualSubstructure(M, D, K, G, 1e-3)
    b = VirtualSubstructure(M, D, K, G, 1e-3)
    for _ in range(50):
        a.step(2.0, None)
        b.step(0.0, np.array([0.0, 2.0, 0.0]))
    np.testing.assert_allclose(a.x, b.x, rtol=1e-13)
    assert np.abs(a.x).max() > 0


def test_reset_and_x_identity():
    vs = VirtualSubstructure(M1, D1, K1, 1.0, 1e-4, x0=[1e-3, 0.0])
    x = vs.x
    vs.step(2.0, 0.0)       # 2 N against the spring's 1 N at x0: 1 N net, v = dt * 1 N / m after one step
    assert vs.x is x and x[1] == pytest.approx(1e-4 / 0.1, rel=1e-3)
    vs.reset()
    np.testing.assert_array_equal(vs.x, [1e-3, 0.0])
    vs.x = [2.0, 3.0]
    assert vs.x is x
    np.testing.assert_array_equal(x, [2.0, 3.0])
    with pytest.raises(ValueError, match="x0"):
        vs.reset([1.0])


@pytest.mark.parametrize("kwargs,key", [
    (dict(M=[[1.0, 0.1], [0.0, 1.0]]), "M must be symmetric"),
    (dict(M=[[1.0, 0.0], [0.0, -1.0]]), "M must be positive definite"),
    (dict(M=[[1.0, np.nan], [np.nan, 1.0]]), "M must be finite"),
    (dict(D=np.eye(3)), "D must have shape"),
    (dict(K=np.eye(1)), "K must have shape"),
    (dict(G=[[1.0, 0.0, 0.0]]), "G must have shape"),
    (dict(dt=0.0), "dt"),
    (dict(dt=np.inf), "dt"),
    (dict(x0=[0.0, 0.0, 0.0]), "x0"),
])
def test_validation(kwargs, key):
    args = dict(M=np.eye(2), D=np.zeros((2, 2)), K=np.eye(2), G=[[1.0, 0.0]], dt=1e-3)
    args.update(kwargs)
    with pytest.raises(ValueError, match=key):
        VirtualSubstructure(**args)


def test_1dof_scaled_interface_matrix():
    # y = G q with G = 2 and f_b entering as G^T f_b (the 1-DOF scalar path)
    a = VirtualSubstructure(M1, D1, K1, 2.0, 1e-4, x0=[1e-3, 0.1])
    b = VirtualSubstructure(M1, D1, K1, 1.0, 1e-4, x0=[1e-3, 0.1])
    for _ in range(100):
        a.step(np.array([1.5]), np.array([0.5]))
        b.step(0.0, 3.5)
    np.testing.assert_allclose(a.x, b.x, rtol=1e-13)
    np.testing.assert_allclose(a.y, 2.0 * a.x[:1], rtol=1e-15)
    np.testing.assert_allclose(a.ydot, 2.0 * a.x[1:], rtol=1e-15)
