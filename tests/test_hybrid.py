"""The per-tick hybrid controller: it is the paper's equations in order; the log has every field."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.hybrid import HybridController
from controller.record import ADAPTATION, TickLayout
from runner.build import build_controller, tick_fields
from runner.loop import run_hybrid_test


class _Transcription:
    """The tick of one interface and one virtual DOF written out from the paper, on Python floats.

    Eq. (4) gap, a backward difference (low-passed) for g', Eq. (12) P_in and its integral,
    Algorithm 1, Eqs. (10)-(11) with the basis of Eq. (7), the peak filter, and the exact
    ZOH step of Eq. (1); it shares no code with the controller but the filters' coefficients.
    """

    def __init__(self, c: HybridController, P: np.ndarray):
        self.c, self.dt = c, c.dt
        self.P = P.tolist()
        self.lam = float(np.linalg.eigvalsh(P.T @ P)[-1])
        self.theta = [0.0] * len(P)
        self.x = [0.0, 0.0]
        self.prev = None
        self.lp = 0.0
        self.e = 0.0
        self.a_mu, self.a_g = 1.0, 0.0
        self.s = [[0.0, 0.0] for _ in c.peak.sections]
        (self.a00, self.a01, self.b0, self.c0), (self.a10, self.a11, self.b1, self.c1) = c.virtual._phi.tolist()
        p = c.params
        self.p = p

    def step(self, k, y_exp, force):
        c, dt, p = self.c, self.dt, self.p
        t = k * dt
        q, v = self.x
        gap = float(c.virtual.G[0, 0]) * q - y_exp
        d = 0.0 if self.prev is None else (gap - self.prev) / dt
        self.prev = gap
        if c.rate.cutoff_hz:
            al = math.exp(-2 * math.pi * c.rate.cutoff_hz * dt)
            self.lp = al * self.lp + (1 - al) * d
            d = self.lp
        p_in = force * d
        self.e += p_in * dt
        viol = p_in < p.p_lim or p_in != p_in          # P_in == P_lim changes nothing
        if c.supervisor.enabled:
            if viol:
                self.a_g = min(self.a_g + p.da_gamma_up, 1.0)
                self.a_mu = max(self.a_mu - p.da_mu_down, 0.0)
            elif p_in > p.p_lim:
                self.a_g = max(self.a_g - p.da_gamma_down, 0.0)
            mu, gamma = p.mu_init * self.a_mu ** p.b_mu, p.gamma_max * self.a_g ** p.b_gamma
        else:
            mu, gamma = p.mu_init, 0.0
        mu_bar = dt * mu / (self.lam + gamma)
        nu = 1.0 - mu_bar * gamma
        w = []
        for om in c.omegas.tolist():
            w += [math.cos(om * t), -math.sin(om * t)]
        z = [sum(self.P[i][j] * w[i] for i in range(len(w))) for j in range(len(w))]
        self.theta = [nu * th - mu_bar * gap * zj for th, zj in zip(self.theta, z)]
        u_ff = sum(wi * th for wi, th in zip(w, self.theta))
        if len(self.s) == 1:
            (b0, b1, b2, a1, a2), = c.peak.sections
            st = self.s[0]
            u = b0 * u_ff + st[0]
            st[0], st[1] = b1 * u_ff - a1 * u + st[1], b2 * u_ff - a2 * u
        else:                       # H = 1 - prod(notches)
            x = u_ff
            for (b0, b1, b2, a1, a2), st in zip(c.peak.sections, self.s):
                y = b0 * x + st[0]
                st[0], st[1] = b1 * x - a1 * y + st[1], b2 * x - a2 * y
                x = y
            u = u_ff - x
        ramp = 1.0 if t >= c.ramp_s else t / c.ramp_s
        f_ext = float(c.f_ext_amp[0]) * ramp * math.cos(c.omega0 * t)
        self.x = [self.a00 * q + self.a01 * v - self.b0 * force + self.c0 * f_ext,
                  self.a10 * q + self.a11 * v - self.b1 * force + self.c1 * f_ext]
        return u, {"gap": gap, "gap_rate": d, "power_in": p_in, "energy_in": self.e, "mu": mu,
                   "gamma": gamma, "mu_bar": mu_bar, "nu": nu, "a_mu": self.a_mu, "a_gamma": self.a_g,
                   "violation": float(viol), "f_ext": f_ext, "u_ff": u_ff, "u": u}


@pytest.mark.parametrize("supervised", [True, False])
@pytest.mark.parametrize("n_harmonics", [1, 3])
def test_the_tick_is_the_papers_equations_in_order(numerical_cfg, supervised, n_harmonics):
    """HybridController.step against a plain transcription of Eqs. (1), (4), (7), (10)-(12) and Algorithm 1."""
    cfg = numerical_cfg(f"supervisor.enabled={str(supervised).lower()}",
                        f"adaptation.n_harmonics={n_harmonics}", "gap_rate.cutoff_hz=500",
                        "excitation.ramp_s=0.01", "supervisor.p_lim=-0.001")
    rng = np.random.default_rng(1)
    n_theta = 2 * n_harmonics
    P = np.eye(n_theta) * 0.01 + 0.002 * rng.standard_normal((n_theta, n_theta))
    for a in (build_controller(cfg, compiled=False), build_controller(cfg)):     # the reference, the compiled
        a.start_adaptation(P)
        b = _Transcription(build_controller(cfg, compiled=False), P)
        row = a.layout.new_row()
        y = np.zeros(1)
        f = np.zeros(1)
        rng = np.random.default_rng(1)
        rng.standard_normal((n_theta, n_theta))       # the draws of P: the inputs follow them, as they did
        for k in range(3000):
            # a synthetic plant response: some harmonic content plus noise
            y[0] = 1e-3 * math.sin(314.159 * k * 1e-4 + 0.3) + 1e-5 * rng.standard_normal()
            f[0] = 0.5 * math.cos(314.159 * k * 1e-4) + 0.01 * rng.standard_normal()
            ua = a.step(y, f, row)[0]
            ub, sig = b.step(k, float(y[0]), float(f[0]))
            assert ub == pytest.approx(ua, rel=1e-9, abs=1e-15)
        np.testing.assert_allclose(b.theta, a.theta, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(b.x, a.virtual.x, rtol=1e-9, atol=1e-15)
        assert b.e == pytest.approx(a.e_in, rel=1e-9)
        assert b.a_mu == a.supervisor.a_mu and b.a_g == a.supervisor.a_gamma
        for name, v in sig.items():       # the row holds the tick's signals (controller.record)
            assert row[a.layout.offset[name]] == pytest.approx(v, rel=1e-9, abs=1e-15), name
        np.testing.assert_allclose(row[a.layout.slice("theta")], b.theta, rtol=1e-9, atol=1e-15)
        assert a.supervisor.violations > 0 or not supervised


def test_log_holds_every_field_of_every_tick(numerical_cfg, numerical_p_gu, tmp_path):
    from runlog import read_attachments, read_json_channel, read_metadata, read_ticks
    cfg = numerical_cfg("run.duration_s=0.5", "run.name=short")
    res = run_hybrid_test(cfg, tmp_path, p_gu=numerical_p_gu)
    d = read_ticks(res.log_path)
    required = ["y_vir", "y_exp", "gap", "gap_rate", "force", "u", "power_in", "energy_in", "mu",
                "gamma", "nu", "a_mu", "a_gamma", "theta"]
    assert set(required) <= set(d)
    assert len(d["t"]) == res.ticks == 5000
    assert np.all(np.diff(d["t"]) > 0)
    # the logged signals are the physics: gap = y_vir - y_exp and P_in = lambda * gap_rate
    np.testing.assert_allclose(d["gap"], d["y_vir"] - d["y_exp"], atol=1e-15)
    np.testing.assert_allclose(d["power_in"], d["force"] * d["gap_rate"], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.cumsum(d["power_in"]) * 1e-4, d["energy_in"], rtol=1e-9, atol=1e-15)
    assert d["theta"].shape == (5000, 2)
    att = read_attachments(res.log_path)
    assert "config.toml" in att and any(k.startswith("mjcf/") for k in att)
    assert b"numerical_case" in b"".join(v for k, v in att.items() if k.startswith("mjcf/"))
    meta = read_metadata(res.log_path)
    assert "software" in meta
    summary = read_json_channel(res.log_path, "/summary")
    assert summary and summary[-1][1]["stop_reason"] == "completed"


def test_runs_in_a_row_log_through_one_kept_writer_and_a_single_run_keeps_none(numerical_cfg, numerical_p_gu,
                                                                              tmp_path, monkeypatch):
    import runlog.writer as W
    from runlog import read_log
    W._drop_spare()
    started = []
    init = W._Spare.__init__
    monkeypatch.setattr(W._Spare, "__init__", lambda self: (started.append(1), init(self))[1])
    run_hybrid_test(numerical_cfg("run.duration_s=0.2", "run.name=a"), tmp_path, p_gu=numerical_p_gu)
    assert W._spare is None and not started                    # a single run keeps none
    for name in "bc":
        run_hybrid_test(numerical_cfg("run.duration_s=0.2", f"run.name={name}"), tmp_path, p_gu=numerical_p_gu,
                        keep_writer=True)
    assert len(started) == 1 and W._spare.proc.poll() is None   # c wrote through the writer b kept
    for name in "abc":
        log = read_log(tmp_path / f"{name}.mcap")
        assert log.complete and len(log.ticks["t"]) == 2000 and log.metadata["end"]["status"] == "closed"
    rt = run_hybrid_test(numerical_cfg("run.duration_s=0.05", "run.name=d"), tmp_path, p_gu=numerical_p_gu,
                         realtime=True, keep_writer=True)
    assert rt.stop_reason == "completed" and len(started) == 1    # real time never takes it
    assert read_log(tmp_path / "d.mcap").complete
    W._drop_spare()


def test_fields_match_the_record():
    f = tick_fields(TickLayout(n_vir=1, n_iface=1, n_omega=1))
    assert sum(x.size for x in f) == 26          # 23 scalars, 1 per virtual DOF, 2 for theta
    g = tick_fields(TickLayout(n_vir=1, n_iface=2, n_omega=1, compensator=True, passivity=True))
    assert {x.name: x.size for x in g}.items() >= {"comp": 6, "pc_alpha": 1, "pc_energy": 1}.items()
    assert [x.name for x in f][:2] == ["t", "phase"]


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "reference"])
def test_kept_series_are_the_logs_ticks_bit_for_bit(numerical_cfg, tmp_path, compiled):
    """``keep``: the fields a study plots, in memory, equal to what its log reads back (every tick of the
    identification, the rest and the adaptation, across the blocks the events cut), so a study need not
    read its log again."""
    from runlog import read_ticks
    cfg = numerical_cfg("identification.settle_s=0.2", "identification.record_s=0.2", "run.duration_s=0.3",
                        "run.name=kept")
    keep = ("t", "phase", "gap", "theta", "mu")
    res = run_hybrid_test(cfg, tmp_path, keep=keep, compiled=compiled)
    assert res.stop_reason == "completed", res.message
    d = read_ticks(res.log_path)
    assert list(res.series) == list(keep)
    assert len(d["t"]) > res.ticks         # the rest between the phases is logged too
    assert set(np.unique(d["phase"])) == {0.0, 1.0, 2.0}   # identification, rest, adaptation
    for k in keep:
        assert res.series[k].shape == d[k].shape, k
        np.testing.assert_array_equal(res.series[k], d[k], err_msg=k)
    # without a log, the same values
    res2 = run_hybrid_test(cfg, None, keep=("gap",), compiled=compiled)
    np.testing.assert_array_equal(res2.series["gap"], d["gap"])
    with pytest.raises(ValueError, match="'thetta'"):
        run_hybrid_test(cfg, None, keep=("gap", "thetta"))


def _track_answers(rig) -> dict:
    """Wrap ``rig.read`` / ``rig.write``: the dict's ``answered`` says whether the last sample read has
    been answered by a write, ``writes`` counts the writes."""
    state = {"answered": True, "writes": 0}
    real_read, real_write = rig.read, rig.write

    def read():
        state["answered"] = False
        return real_read()

    def write(cmd):
        real_write(cmd)
        state["answered"] = True
        state["writes"] += 1
    rig.read, rig.write = read, write
    return state


def test_in_real_time_the_rows_go_over_right_after_the_ticks_command(numerical_cfg, numerical_p_gu, tmp_path,
                                                                     monkeypatch):
    """Real time: every REALTIME_BLOCK_TICKS rows go to the log and the metrics right after the tick's
    command is written, in the wait for the next sample; never between a sample and the command that
    answers it (the headless blocks of 2048 rows, handed over when the next row was taken, cost a HIL
    host a millisecond there: ten samples at 10 kHz)."""
    import runner.loop as L
    from runlog import read_ticks
    from rig.sim.rig import make_sim_rig
    cfg = numerical_cfg("run.dt=1e-3", "run.duration_s=0.5", "run.name=rt_rows",
                        "realtime.max_consecutive_overruns=1000000000")   # late ticks on a busy CI machine
    rig = make_sim_rig(cfg)                                                # do not change the order checked
    state = _track_answers(rig)
    handed = []
    real_flush = L._Rows.flush

    def flush(self):
        handed.append((self.n, state["answered"]))
        real_flush(self)
    monkeypatch.setattr(L._Rows, "flush", flush)
    res = run_hybrid_test(cfg, tmp_path, p_gu=numerical_p_gu, rig=rig, realtime=True)
    assert res.stop_reason == "completed", res.message
    # never more than a real-time block at once (the headless 2048, or the run's whole 500, before);
    # each full block went over after its tick's write (an event hands the log the rows before it,
    # the block itself goes over when it is full)
    assert max(n for n, _ in handed) <= L.REALTIME_BLOCK_TICKS, handed
    blocks = [a for n, a in handed if n == L.REALTIME_BLOCK_TICKS]
    assert blocks and all(blocks), handed
    assert len(read_ticks(res.log_path)["t"]) == res.ticks      # every tick on record


def test_in_real_time_the_loops_events_go_one_per_tick_after_its_command(numerical_cfg, numerical_p_gu, tmp_path,
                                                                         monkeypatch):
    """Real time: the events the loop meets (a driver's, skips, overruns) are written one per tick, once
    the tick's command is out, never between a sample and the command that answers it, and all of them
    in order, each with the time it happened. A drain of a HIL driver's events wrote them in a row
    there: 100-350 us on this project's VM, several samples at 10 kHz."""
    import runlog
    from runlog import read_json_channel
    from rig.sim.rig import make_sim_rig
    cfg = numerical_cfg("run.dt=1e-3", "run.duration_s=0.6", "run.name=rt_events",
                        "realtime.max_consecutive_overruns=1000000000")
    rig = make_sim_rig(cfg)
    real_read = rig.read                           # (the driver's events read the time unwrapped)
    state = _track_answers(rig)
    state["burst"] = 0

    def events():                                  # a burst of five driver events at every drain
        state["burst"] += 1
        t = real_read().t
        return [(t, "test.burst", f"burst {state['burst']} event {j}") for j in range(5)]
    rig.events = events
    written = []
    real_event = runlog.McapLogger.event

    def event(self, t, kind, message, **data):
        if kind == "test.burst":
            written.append((state["answered"], state["writes"], message))
        real_event(self, t, kind, message, **data)
    monkeypatch.setattr(runlog.McapLogger, "event", event)
    res = run_hybrid_test(cfg, tmp_path, p_gu=numerical_p_gu, rig=rig, realtime=True)
    assert res.stop_reason == "completed", res.message
    assert len(written) == 5 * state["burst"] and state["burst"] >= 100
    in_loop = [(a, w) for a, w, _ in written if w < state["writes"]]     # (the last drain's, at the end)
    assert all(a for a, _ in in_loop), "an event was written between a sample and its command"
    per_tick = {}
    for _, w in in_loop:
        per_tick[w] = per_tick.get(w, 0) + 1
    assert max(per_tick.values()) == 1, "more than one queued event in one tick"
    logged = [(t, m["message"]) for t, m in read_json_channel(res.log_path, "/events") if m["kind"] == "test.burst"]
    assert [m for _, m in logged] == [m for _, _, m in written]           # every one, in order
    assert [t for t, _ in logged] == sorted(t for t, _ in logged)


def _rig_raising_at(cfg, n: int, error: BaseException):
    """The simulated rig of ``cfg``, whose ``n``-th write raises ``error`` instead of writing."""
    from rig.sim.rig import make_sim_rig
    rig = make_sim_rig(cfg)
    calls = {"n": 0}
    real_write = rig.write

    def write(cmd):
        calls["n"] += 1
        if calls["n"] == n:
            raise error
        real_write(cmd)
    rig.write = write
    return rig


def test_interrupt_leaves_a_readable_log(numerical_cfg, numerical_p_gu, tmp_path):
    """Ctrl-C inside the loop: the run stops safely, the rig is closed and the log is complete."""
    from runlog import read_json_channel, read_ticks
    cfg = numerical_cfg("run.duration_s=2", "run.name=interrupted")
    rig = _rig_raising_at(cfg, 3000, KeyboardInterrupt())
    res = run_hybrid_test(cfg, tmp_path, p_gu=numerical_p_gu, rig=rig)
    assert res.stop_reason == "interrupted"
    assert rig.state.value == "finalized"
    d = read_ticks(res.log_path)
    assert len(d["t"]) == 2999
    kinds = [m["kind"] for _, m in read_json_channel(res.log_path, "/events")]
    assert "interrupted" in kinds


def test_skipped_rig_samples_are_logged_as_episodes_that_count_every_one(numerical_cfg, numerical_p_gu, tmp_path):
    """A rig that takes an extra sample without a command every 7th write (as a target does while
    a poor link's command is missing): the loop advances the virtual model over each skip, and logs
    an episode of them as its first skip and one sum (an event costs a real-time loop ~22 us; one per
    skip was up to ~1000 a second over a poor 10 kHz link), the sums counting every missed sample."""
    from rig.driver import EPISODE_QUIET_S, EPISODE_SPAN_S
    from rig.sim.rig import make_sim_rig
    from runlog import read_json_channel

    cfg = numerical_cfg("run.duration_s=2.5", "run.name=skips")
    rig = make_sim_rig(cfg)
    real_write, calls = rig.write, {"n": 0, "extra": 0}

    def write(cmd):
        calls["n"] += 1
        real_write(cmd)
        if calls["n"] % 7 == 0:
            real_write(cmd)                            # one rig sample more: the loop never saw it
            calls["extra"] += 1
    rig.write = write
    res = run_hybrid_test(cfg, tmp_path, p_gu=numerical_p_gu, rig=rig)
    assert res.stop_reason == "completed", res.message
    skips = [m for _, m in read_json_channel(res.log_path, "/events") if m["kind"] == "skip"]
    firsts = [m for m in skips if "skips" not in m["data"]]
    sums = [m for m in skips if "skips" in m["data"]]
    assert all(m["data"]["missed"] == 1 for m in firsts), firsts
    missed = len(firsts) + sum(m["data"]["missed"] - 1 for m in sums)   # a sum counts its first too
    assert calls["extra"] - 1 <= missed <= calls["extra"], (missed, calls)   # (the last write's: never read)
    assert sum(m["data"]["skips"] for m in sums) + len(firsts) - len(sums) == missed
    assert res.stats["skipped_samples"] == missed                # the run's own count, the same
    assert 2 <= len(skips) <= 2 * (math.ceil(cfg.run.duration_s / EPISODE_SPAN_S) + 2) < calls["extra"], skips
    assert EPISODE_QUIET_S * 7 < 1                        # (the quiet period never ends an episode here)


def test_compute_time_leaves_out_the_wait_for_the_rigs_sample(numerical_cfg, numerical_p_gu, tmp_path):
    """A rig whose read() waits for its next sample (as a HIL driver waits 1 ms for the target, its
    clock master): the logged compute_time is the tick's own work, from its measurement in hand to
    the command written, not the wait (with the wait in it every tick would log over 1 ms)."""
    import time
    from rig.sim.rig import make_sim_rig
    from runlog import read_ticks

    cfg = numerical_cfg("run.duration_s=0.2", "run.name=waits")
    rig = make_sim_rig(cfg)
    real_read, real_write = rig.read, rig.write
    fresh = {"after_write": False}

    def read():
        if fresh["after_write"]:
            fresh["after_write"] = False
            time.sleep(1e-3)                         # the next sample comes
        return real_read()

    def write(cmd):
        real_write(cmd)
        fresh["after_write"] = True
    rig.read, rig.write = read, write
    res = run_hybrid_test(cfg, tmp_path, p_gu=numerical_p_gu, rig=rig)
    assert res.stop_reason == "completed", res.message
    ticks = read_ticks(res.log_path)
    adapt = ticks["phase"] == ticks["phase"].max()
    c = ticks["compute_time"][adapt]
    assert c.size >= 150 and np.all(c > 0.0), c.size
    assert np.median(c) < 0.5e-3, np.percentile(c, [50, 90, 99])


def test_a_run_uses_one_blas_thread_and_gives_the_pool_back(numerical_cfg):
    """During a run the BLAS libraries run one thread (a pool's worker spun 20-110 ms on the other
    core after each call, the core of a HIL target or of another sweep worker), the identification's
    fits included; after it the pool is as it was."""
    from threadpoolctl import threadpool_info, threadpool_limits

    def blas_threads():
        return sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})

    seen = []
    cfg = numerical_cfg("run.duration_s=0.2", "identification.settle_s=0.2", "identification.record_s=0.2",
                        "run.name=blas")
    with threadpool_limits(limits=2):
        assert blas_threads() == [2]
        res = run_hybrid_test(cfg, None, progress=lambda f, text: seen.append(blas_threads()))
        assert res.stop_reason == "completed", res.message
        assert blas_threads() == [2]
    assert seen and all(s == [1] for s in seen), seen


def test_divergence_is_stopped_and_logged(numerical_cfg, numerical_p_gu, tmp_path):
    from runlog import read_json_channel
    cfg = numerical_cfg("supervisor.enabled=false", "run.duration_s=10", "run.divergence_gap_m=0.005")
    res = run_hybrid_test(cfg, tmp_path, p_gu=numerical_p_gu)
    assert res.stop_reason == "diverged" and "divergence_gap_m" in res.message
    ev = read_json_channel(res.log_path, "/events")
    assert any(m["kind"] == "diverged" for _, m in ev)


def test_host_energy_interlock_stops_the_test(numerical_cfg, numerical_p_gu):
    cfg = numerical_cfg("supervisor.enabled=false", "run.duration_s=10", "safety.energy_out_j=0.01")
    res = run_hybrid_test(cfg, None, p_gu=numerical_p_gu)
    assert res.stop_reason == "safety" and "energy" in res.message
    assert res.metrics["energy_outflow_j"] == pytest.approx(0.01, rel=0.05)


def test_p_gu_from_an_earlier_run_or_the_configuration(numerical_cfg, tmp_path):
    """identification.source = 'file' (an MCAP log or a JSON) and 'config' reuse a P_gu."""
    from runner.build import load_p_gu, save_p_gu
    cfg = numerical_cfg("identification.settle_s=1", "identification.record_s=1", "run.name=ident")
    ident = run_hybrid_test(cfg, tmp_path, identify_only=True)
    P = np.array(ident.p_gu)
    np.testing.assert_array_equal(load_p_gu(ident.log_path), P)
    save_p_gu(tmp_path / "p.json", P, {"note": "test"})
    for src in (f"identification.file='{ident.log_path}'", f"identification.file='{tmp_path / 'p.json'}'"):
        res = run_hybrid_test(numerical_cfg("identification.source='file'", src, "run.duration_s=0.01"), None)
        np.testing.assert_array_equal(np.array(res.p_gu), P)
    given = numerical_cfg("identification.source='config'", f"identification.p_gu={P.tolist()}",
                          "run.duration_s=0.01")
    assert np.array(run_hybrid_test(given, None).p_gu) == pytest.approx(P, rel=1e-15)
    with pytest.raises(ValueError, match="identification.file: no such file"):
        load_p_gu(tmp_path / "missing.json")


def test_scenario_change_during_a_run_is_logged(numerical_cfg, numerical_p_gu, tmp_path):
    from runlog import read_json_channel
    cfg = numerical_cfg("run.duration_s=1.0", "run.name=scenario",
                        'rig.events=[{t_s=0.4, target="joint.stroke.damping", value=3.0}]')
    res = run_hybrid_test(cfg, tmp_path, p_gu=numerical_p_gu)
    ev = [m for _, m in read_json_channel(res.log_path, "/events") if m["kind"] == "scenario"]
    assert len(ev) == 1 and "joint.stroke.damping := 3.0" in ev[0]["message"]
    assert ev[0]["t"] == pytest.approx(0.4, abs=1e-3)


def test_skip_keeps_the_virtual_time_locked_to_the_rig(numerical_cfg):
    """Missed samples: the virtual component integrates on, the tick counter follows the rig's clock.

    The interface force of the missed ticks is the line from the last measured one to the new
    measurement's: exact for a force that changes linearly (here a ramp), where holding either end
    (ZOH) puts an impulse error into the virtual substructure that rings at its natural frequency.
    """
    cfg = numerical_cfg()
    a, b = build_controller(cfg, compiled=False), build_controller(cfg, compiled=False)
    P = np.eye(2) * 0.01
    a.start_adaptation(P)
    b.start_adaptation(P)
    y = np.zeros(1)

    def force(k):
        return np.full(1, 0.2 + 0.05 * k)
    for k in range(10):
        a.step(y, force(k))
        b.step(y, force(k))
    for k in range(10, 13):            # a: the missed ticks with their forces; b: skips them
        a.virtual.step(-force(k), a.f_ext_amp * math.cos(a.omega0 * a.k * a.dt))
        a.k += 1
    g1, v1 = float(b.gap[0]), float(b.gap_rate[0])
    f = force(13)                      # the measurement after the missed ticks
    b.skip(3, f)
    assert b.k == a.k == 13
    np.testing.assert_allclose(b.virtual.x, a.virtual.x, rtol=1e-12, atol=1e-18)
    b.step(y, f)
    # the rate spans the skip: the mean rate since the last gap (no false power spike, no restart
    # from 0), through the low pass that held its state over the missed ticks
    mean = (float(b.gap[0]) - g1) / (4 * b.dt)
    lp = b.rate._lp
    expected = mean if lp is None else lp.alpha * v1 + (1 - lp.alpha) * mean
    assert b.gap_rate[0] == pytest.approx(expected, rel=1e-12) and abs(b.gap_rate[0]) > 0


@pytest.mark.parametrize("compiled", [False, True], ids=["reference", "compiled"])
def test_the_missed_ticks_count_in_e_in_and_in_algorithm_1(numerical_cfg, compiled):
    """The ticks a skip passed over are ticks of E_in and of Algorithm 1, once the next measurement
    tells what they were: each adds (its interpolated force) . (the rate over the span) dt to E_in and
    counts as a violation when that power is below P_lim. A host that misses samples while the
    transfer system puts power out must still lower mu for them, and the energy interlock must see
    the energy of the whole run."""
    c = build_controller(numerical_cfg("supervisor.p_lim=-1e-9", "gap_rate.cutoff_hz=0"), compiled=compiled)
    c.start_adaptation(np.eye(2) * 0.01)
    f0, f1 = 2.0, 4.0
    for _ in range(10):
        c.step(np.zeros(1), np.full(1, f0))
    e0, v0, a0 = c.e_in, c.supervisor.violations, c.supervisor.a_mu
    c.skip(3, np.full(1, f1))
    c.step(np.full(1, 1e-3), np.full(1, f1))       # y_exp jumps up: the gap falls, the rate is negative
    gr = float(c.gap_rate[0])
    assert f1 * gr < -1.0                           # far below P_lim on each of the four ticks
    lam = [f0 + (f1 - f0) * j / 4 for j in (1, 2, 3, 4)]
    assert c.e_in == pytest.approx(e0 + c.dt * sum(x * gr for x in lam), rel=1e-12)
    assert c.supervisor.violations == v0 + 4
    assert c.supervisor.a_mu == pytest.approx(max(0.0, a0 - 4 * c.params.da_mu_down), rel=1e-12)


def test_skip_keeps_the_peak_filter_locked_to_the_rig(numerical_cfg):
    """Missed samples do not shift the demand: the peak filter runs on through them.

    ``a`` gets every tick; ``b`` misses three of them (the same held force).
    With the adaptation frozen (mu ~ 0) the demand depends on the rig's time
    only, so after the miss both must send the same demand. A peak filter that
    stood still over the miss would lag by three samples (16 deg at 50 Hz).
    """
    cfg = numerical_cfg("adaptation.mu_init=1e-12", "supervisor.enabled=false")
    assert cfg.peak_filter.enabled
    a, b = build_controller(cfg, compiled=False), build_controller(cfg, compiled=False)
    P = np.array([[0.5, -0.2], [0.2, 0.5]])
    for c in (a, b):
        c.start_adaptation(P)
        c.lms.theta[:] = [1e-3, 4e-4]
    y, f = 1e-4, 0.2
    def tick(c):
        return float(c.step(np.full(1, y), np.full(1, f))[0])
    for _ in range(2000):
        tick(a), tick(b)
    for _ in range(3):
        tick(a)
    b.skip(3, np.full(1, f))
    assert b.k == a.k
    ua, ub = [tick(a) for _ in range(200)], [tick(b) for _ in range(200)]
    np.testing.assert_allclose(ub, ua, rtol=1e-9, atol=1e-12)
    assert max(map(abs, ua)) > 1e-4          # the demand is not trivially zero


def test_a_glitch_holds_theta_and_the_supervisor(numerical_cfg):
    """After a skip (or a target that held its demand) theta and a_mu / a_gamma stay put for
    adaptation.hold_after_glitch_s, then the adaptation resumes; without it nothing is held."""
    c = build_controller(numerical_cfg("adaptation.hold_after_glitch_s=0.002", "supervisor.p_lim=-1e-6"),
                         compiled=False)
    r = build_controller(numerical_cfg("supervisor.p_lim=-1e-6"), compiled=False)       # the same, without holds
    assert c.hold_ticks == 20 and r.hold_ticks == 0                     # 2 ms at 10 kHz
    f = 0.3
    for x in (c, r):
        x.start_adaptation(np.array([[0.5, -0.2], [0.2, 0.5]]))

    def tick(x, k):
        y = 1e-3 * math.sin(300.0 * k * x.dt)
        return x.step(np.full(1, y), np.full(1, f))

    def state(x):
        return x.theta.copy(), (x.supervisor.a_mu, x.supervisor.a_gamma)
    for k in range(500):
        tick(c, k), tick(r, k)
    for x in (c, r):
        x.skip(2, np.full(1, f))
    (tc, ac), (tr, ar) = state(c), state(r)
    for k in range(502, 522):
        tick(c, k), tick(r, k)
        assert c.mu_bar == 0.0 and c.supervisor.held
        assert r.mu_bar > 0.0 and not r.supervisor.held
    np.testing.assert_array_equal(c.theta, tc)
    assert state(c)[1] == ac
    assert np.any(r.theta != tr) and state(r)[1] != ar        # there was something to hold
    tick(c, 522)
    assert not c.supervisor.held and c.mu_bar > 0.0 and np.any(c.theta != tc)
    c.hold_adaptation()                                       # Status.DEMAND_HELD from a HIL target
    tick(c, 523)
    assert c.supervisor.held and c.supervisor.held_ticks == 2 + 20 + 1     # the missed ticks are held too


def test_no_hold_during_identification(numerical_cfg):
    c = build_controller(numerical_cfg("adaptation.hold_after_glitch_s=0.01"), compiled=False)
    c.start_identification(1e-4, 0.1, 0.05)
    c.skip(3, np.zeros(1))
    c.hold_adaptation()
    assert c.supervisor._hold_left == 0


def test_an_unexpected_exception_is_on_record_and_raised(numerical_cfg, numerical_p_gu, tmp_path):
    """An exception that is no stop of the loop's own (a fault of the rig's code, an identification a stall
    spoiled) ends the run with the rig closed, is raised to the caller, and the log says so: its summary
    "error" with the exception's type and text, not "completed", and every tick before it is there."""
    from runlog import read_json_channel, read_ticks
    cfg = numerical_cfg("run.duration_s=2", "run.name=faulted")
    rig = _rig_raising_at(cfg, 3000, ZeroDivisionError("a bug in the rig's code"))
    with pytest.raises(ZeroDivisionError, match="a bug in the rig's code"):
        run_hybrid_test(cfg, tmp_path, p_gu=numerical_p_gu, rig=rig)
    assert rig.state.value == "finalized"
    log = tmp_path / "faulted.mcap"
    assert len(read_ticks(log)["t"]) == 2999
    summary = read_json_channel(log, "/summary")[-1][1]
    assert (summary["stop_reason"], summary["message"]) == ("error", "ZeroDivisionError: a bug in the rig's code")
    events = [m for _, m in read_json_channel(log, "/events") if m["kind"] == "error"]
    assert [m["message"] for m in events] == ["ZeroDivisionError: a bug in the rig's code"]


def test_a_headless_log_asks_its_writer_to_poll_often_a_realtime_one_does_not(numerical_cfg, numerical_p_gu,
                                                                                 tmp_path, monkeypatch):
    """A headless loop fills the log's pipe in milliseconds: its writer must not sleep 5 ms on it."""
    import runlog
    from runlog.writer import HEADLESS_POLL_S

    asked = []
    real = runlog.McapLogger
    monkeypatch.setattr(runlog, "McapLogger", lambda *a, **k: (asked.append(k.get("poll_s")), real(*a, **k))[1])
    run_hybrid_test(numerical_cfg("run.duration_s=0.05", "run.name=h"), tmp_path, p_gu=numerical_p_gu)
    run_hybrid_test(numerical_cfg("run.duration_s=0.05", "run.name=r"), tmp_path, p_gu=numerical_p_gu, realtime=True)
    assert asked == [HEADLESS_POLL_S, None] and HEADLESS_POLL_S < 0.005


def test_in_real_time_every_move_of_the_pacers_schedule_is_an_event(numerical_cfg, numerical_p_gu, tmp_path,
                                                                    monkeypatch):
    """A move of the schedule by half a period (rig.pacing, "Phase") is on record in /events, each one."""
    import rig.pacing as RP
    from runlog import read_json_channel
    real_wait = RP.Pacer.wait

    def wait(self):
        tm = real_wait(self)
        if tm.k in (100, 300):                     # as if stalls had kept landing on these deadlines
            tm.shifted = True
        return tm
    monkeypatch.setattr(RP.Pacer, "wait", wait)
    monkeypatch.setattr(RP.Pacer, "_periodic_stall", lambda self, k: False)   # no move of a busy machine's own
    cfg = numerical_cfg("run.dt=1e-3", "run.duration_s=0.5", "run.name=rt_shift",
                        "realtime.max_consecutive_overruns=1000000000")
    res = run_hybrid_test(cfg, tmp_path, p_gu=numerical_p_gu, realtime=True)
    assert res.stop_reason == "completed", res.message
    shifts = [m for _, m in read_json_channel(res.log_path, "/events") if m["kind"] == "phase_shift"]
    assert len(shifts) == 2 and "half a period" in shifts[0]["message"]
