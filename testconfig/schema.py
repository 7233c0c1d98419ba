"""The schema of a hybrid test: every key, its unit, default and range, written once.

One frozen dataclass per TOML table (:mod:`testconfig.spec` does the
coercion and the checks); :class:`TestConfig` is the whole file. The
parameter records the components take are defined here too, so that their
ranges exist once: :class:`SupervisorParams` (Algorithm 1, taken by
:mod:`controller.supervisor`), :class:`SensorParams`, :class:`DirectDriveParams`
and :class:`CascadedDriveParams` (taken by :mod:`rig.sim`).

All values are SI (m, N, s, kg; Hz only in keys named ``*_hz``). Checks that
need more than the configuration (the model file, the drive's binding to it,
scenario targets, a P_gu file's content) run in :func:`runner.build.preflight`,
before the first tick.
"""
from __future__ import annotations

import math
import pathlib
import urllib.parse
from dataclasses import dataclass
from typing import Literal

import numpy as np

from testconfig.spec import ConfigError, Matrix, Section, param, section

__all__ = ["TestConfig", "Run", "RigConfig", "RigLimits", "Sensors", "SensorParams", "ScenarioEvent",
           "DirectDriveParams", "CascadedDriveParams", "DRIVE_PARAMS", "Virtual", "Excitation",
           "Identification", "Adaptation", "Algorithm1", "Reidentify", "SupervisorParams", "Supervisor", "PeakFilter",
           "Compensator", "COMPENSATOR_PARAMS", "HarmonicParams", "NoneParams", "GainParams", "PolynomialParams",
           "AtsParams", "Passivity",
           "GapRate", "Safety", "Realtime", "Log", "Target", "TargetFaults", "HIL_URL_OPTIONS", "parse_hil_url"]

INF = math.inf
#: the form of a HIL target's address
#: the host driver's link options a HIL URL may carry (``udp://HOST:PORT?max_outage_ms=100&max_lost=200``):
#: handshake timeout [ms], late tolerance [ms], consecutive lost ticks and time without a packet [ms]
#: before the host stops safely, the watchdog [ms] and the disable ramp [ms] it asks the target for
HIL_URL_OPTIONS = ("handshake_ms", "late_ms", "max_lost", "max_outage_ms", "watchdog_ms", "ramp_ms", "busy_wait_ms")


def parse_hil_url(url: str) -> tuple[str, int, dict[str, str]]:
    """``udp://HOST:PORT[?KEY=VALUE&...]`` -> (host, port, {key: value}); ValueError if it is not one.

    The one reading of a HIL URL: the configuration checks ``rig.url`` with it, the host driver
    (:class:`rig.hil.udp.UdpRigDriver`) takes its address and options from it.
    """
    try:
        u = urllib.parse.urlsplit(url)
        ok = u.scheme == "udp" and bool(u.hostname) and u.port is not None and not u.path and not u.fragment
        pairs = urllib.parse.parse_qsl(u.query, keep_blank_values=True, strict_parsing=True) if u.query else []
    except ValueError:
        ok = False
    if not ok or (url.endswith("?") and not u.query):
        raise ValueError(f"expected udp://HOST:PORT[?KEY=VALUE&...], got {url!r}")
    return u.hostname, u.port, dict(pairs)


# --------------------------------------------------------------------------- [run]
@dataclass(frozen=True, kw_only=True)
class Run(Section):
    name: str = param("run", "name of the run (file names)")
    dt: float = param(1e-4, "control period", unit="s", gt=0, le=0.01)
    duration_s: float = param(30.0, "length of the adaptation phase", unit="s", gt=0)
    seed: int = param(0, "seed of every random source of the run", ge=0)
    divergence_gap_m: float = param(0.05, "|gap| above which the run is stopped as diverged", unit="m", gt=0)


# --------------------------------------------------------------------------- [rig]
@dataclass(frozen=True, kw_only=True)
class SensorParams(Section):
    """One sensor channel's model (units of the measured quantity, s, Hz); all zero: ideal."""

    noise_std: float = param(0.0, "white noise standard deviation (unit of the quantity)", ge=0)
    resolution: float = param(0.0, "quantization step (0: continuous)", ge=0)
    offset: float = param(0.0, "constant offset")
    bandwidth_hz: float = param(0.0, "first-order bandwidth (0: infinite)", unit="Hz", ge=0)
    delay_s: float = param(0.0, "transport delay, whole samples", unit="s", ge=0)

    @property
    def ideal(self) -> bool:
        """No noise, quantization, offset, bandwidth or delay."""
        return (self.noise_std == 0 and self.resolution == 0 and self.offset == 0
                and self.bandwidth_hz == 0 and self.delay_s == 0)


@dataclass(frozen=True, kw_only=True)
class Sensors(Section):
    force: SensorParams = section(SensorParams, "the load cell (N)")
    position: SensorParams = section(SensorParams, "the encoder as the host reads it (m)")


@dataclass(frozen=True, kw_only=True)
class RigLimits(Section):
    position_m: float = param(INF, "|y_exp| the rig never exceeds: demand clipped, interlock beyond",
                              unit="m", gt=0, inf_ok=True)
    force_n: float = param(INF, "|lambda| interlock", unit="N", gt=0, inf_ok=True)
    velocity_m_s: float = param(INF, "|rod velocity| interlock", unit="m/s", gt=0, inf_ok=True)


@dataclass(frozen=True, kw_only=True)
class ScenarioEvent(Section):
    """A change of a named rig parameter during the run (``[[rig.events]]``)."""

    t_s: float = param(doc="rig time of the change", unit="s", ge=0)
    target: str = param(doc="'kind.name.param' (joint, actuator, tendon, body, sensor) or 'drive.param'")
    value: float = param(doc="the new value (SI)")

    def check(self) -> None:
        if self.target.count(".") < 1:
            raise ConfigError("target", f"must be 'kind.name.param' or 'drive.param', got {self.target!r}")


@dataclass(frozen=True, kw_only=True)
class DirectDriveParams(Section):
    """The demand goes straight to a MuJoCo position actuator (the numerical case)."""

    actuator: str = param("actuator", "name of the position actuator in the model")


@dataclass(frozen=True, kw_only=True)
class CascadedDriveParams(Section):
    """Cascaded P (position) / PI (velocity) / PI (current) drive of a dcmotor (section 5).

    Defaults: the datasheet class of a Copley ST2508S on a Copley servo drive
    (docs/rig.md, models_mjcf/linear_rig/README.md).
    """

    actuator: str = param("motor", "the dcmotor actuator driven")
    joint: str = param("stroke", "the slide joint whose position the encoder reads")
    loop_hz: float = param(10000.0, "position/velocity loop rate", unit="Hz", gt=0)
    kp_pos: float = param(190.0, "position loop: v_ref = kp_pos (x_d - x)", unit="1/s", ge=0)
    vel_ff: float = param(0.0, "velocity feedforward fraction (the paper: none)", ge=0)
    kp_vel: float = param(700.0, "velocity loop P: 0.55 kg * 1273 rad/s, a 200 Hz loop", unit="N s/m", ge=0)
    ki_vel: float = param(7.0e4, "velocity loop I: PI zero at ki/kp = 100 rad/s", unit="N/m", ge=0)
    vel_filter_hz: float = param(1500.0, "first-order low pass on the differenced encoder", unit="Hz", gt=0)
    kp_cur: float = param(14.1, "current loop P: L wc = 1.5e-3 H * 2 pi 1.5 kHz", unit="V/A", ge=0)
    ki_cur: float = param(3.39e4, "current loop I: R wc = 3.6 Ohm * 2 pi 1.5 kHz", unit="V/(A s)", ge=0)
    kf_n_per_a: float = param(11.6, "the drive's force constant estimate", unit="N/A", gt=0)
    ke_v_s_per_m: float = param(11.6, "back-EMF estimate for the feedforward (0: off)", unit="V s/m", ge=0)
    bus_voltage_v: float = param(72.0, "bus voltage", unit="V", gt=0)
    current_limit_a: float = param(14.0, "peak current", unit="A", gt=0)
    force_limit_n: float = param(160.0, "force demand limit", unit="N", gt=0)
    velocity_limit_m_s: float = param(2.0, "velocity reference clamp", unit="m/s", gt=0)
    stroke_limit_m: float = param(0.025, "demand saturation around center_m (paper: 2.5e-2 m)", unit="m", gt=0)
    center_m: float = param(0.0, "the initial position", unit="m")
    encoder_resolution_m: float = param(1.0e-6, "encoder count (0: continuous)", unit="m", ge=0)
    friction_comp_n: float = param(3.2, "Coulomb estimate of the friction compensation: 80 % of Fc = 4 N",
                                   unit="N", ge=0)
    friction_comp_band_m_s: float = param(0.002, "linear band of the compensation around v = 0", unit="m/s", gt=0)
    friction_comp_source: Literal["reference", "measured", "off"] = param(
        "reference", "velocity the compensation's sign follows: v_ref, the filtered measurement, or off")


#: the parameter record of each drive kind (``rig.drive``)
DRIVE_PARAMS = {"direct": DirectDriveParams, "cascaded": CascadedDriveParams}


@dataclass(frozen=True, kw_only=True)
class RigConfig(Section):
    kind: Literal["sim", "udp"] = param("sim", "which rig: the embedded simulated rig, or a HIL target over UDP")
    url: str = param("", "udp://HOST:PORT of the target (kind = 'udp'), optionally ?KEY=VALUE&... of "
                                 "HIL_URL_OPTIONS (the host's link limits)")
    model: str = param("numerical_case", "models_mjcf assembly name or path of an MJCF file")
    drive: Literal["direct", "cascaded"] = param("direct", "drive model")
    drive_params: DirectDriveParams | CascadedDriveParams = param(
        doc="parameters of the drive (the table of rig.drive's kind)", variants=DRIVE_PARAMS, by="drive")
    sensors: Sensors = section(Sensors, "sensor models")
    limits: RigLimits = section(RigLimits, "the rig's own interlocks")
    events: tuple[ScenarioEvent, ...] = param((), "scenario events: [[rig.events]] t_s, target, value")

    def check(self) -> None:
        if self.kind == "udp":
            try:
                options = parse_hil_url(self.url)[2]
            except ValueError:
                raise ConfigError("url", f"expected udp://HOST:PORT for kind = 'udp', got {self.url!r}") from None
            for key, value in options.items():
                if key not in HIL_URL_OPTIONS:
                    raise ConfigError("url", f"unknown link option {key!r} in {self.url!r} "
                                             f"(known: {', '.join(HIL_URL_OPTIONS)})")
                try:
                    ok = float(value) > 0
                except ValueError:
                    ok = False
                if not ok:
                    raise ConfigError("url", f"link option {key} must be a number > 0, got {value!r}")
        object.__setattr__(self, "events", tuple(sorted(self.events, key=lambda e: e.t_s)))


# --------------------------------------------------------------------------- the virtual component
def _rows(m: Matrix) -> list:
    return [list(r) for r in m]


@dataclass(frozen=True, kw_only=True)
class Virtual(Section):
    M: Matrix = param(((0.1,),), "mass matrix", unit="kg")
    D: Matrix = param(((0.05,),), "damping matrix", unit="N s/m")
    K: Matrix = param(((1000.0,),), "stiffness matrix", unit="N/m")
    G: Matrix = param(((1.0,),), "interface map (n_iface x n_dof)")

    def check(self) -> None:
        M, D, K, G = (np.asarray(getattr(self, n), dtype=float) for n in "MDKG")
        n = M.shape[0] if M.ndim == 2 else 0
        for name, A in (("M", M), ("D", D), ("K", K)):
            if A.ndim != 2 or A.shape != (n, n) or n == 0:
                raise ConfigError(name, f"must be a square {n}x{n} matrix, got shape {A.shape}")
        if not np.allclose(M, M.T) or np.any(np.linalg.eigvalsh(0.5 * (M + M.T)) <= 0):
            raise ConfigError("M", f"must be symmetric positive definite (masses > 0), got {_rows(self.M)}")
        if np.any(np.linalg.eigvalsh(0.5 * (D + D.T)) < -1e-12):
            raise ConfigError("D", f"must be positive semi-definite (damping >= 0), got {_rows(self.D)}")
        if np.any(np.linalg.eigvalsh(0.5 * (K + K.T)) < -1e-12):
            raise ConfigError("K", f"must be positive semi-definite (stiffness >= 0), got {_rows(self.K)}")
        if G.ndim != 2 or G.shape[1] != n:
            raise ConfigError("G", f"must be n_iface x {n}, got shape {G.shape}")

    @property
    def n_dof(self) -> int:
        return len(self.M)

    @property
    def n_iface(self) -> int:
        return len(self.G)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(M, D, K, G)`` as float arrays."""
        return tuple(np.array(getattr(self, n), dtype=float) for n in "MDKG")


@dataclass(frozen=True, kw_only=True)
class Excitation(Section):
    """The external force on the virtual DOF.

    ``kind = "harmonic"``: ``f_ext(t) = amplitude_n cos(Omega_0 t)`` (Eq. 6). ``kind = "random"``:
    band-limited Gaussian noise, seeded (:func:`controller.excitation.band_limited_noise`): white
    noise with every Fourier component outside ``band_hz`` removed, scaled to the RMS
    ``amplitude_n`` per DOF; ``frequency_hz`` is then only the nominal frequency of the
    identification probe, of the harmonic basis and of the metrics' period.
    """

    kind: Literal["harmonic", "random"] = param("harmonic", "harmonic: amplitude_n cos(2 pi frequency_hz t); "
                                                "random: band-limited noise of RMS amplitude_n")
    amplitude_n: tuple[float, ...] = param((10.0,), "force amplitude per virtual DOF (random: its RMS)", unit="N")
    frequency_hz: float = param(50.0, "excitation frequency Omega_0 / 2 pi (random: the nominal one)", unit="Hz",
                                gt=0)
    ramp_s: float = param(0.0, "linear ramp-up of the excitation", unit="s", ge=0)
    band_hz: tuple[float, ...] = param((1.0, 20.0), "random: the pass band [low, high] of the noise", unit="Hz")
    seed: int = param(0, "random: seed of the noise", ge=0)

    def check(self) -> None:
        lo_hi = self.band_hz
        if len(lo_hi) != 2 or not 0.0 <= lo_hi[0] < lo_hi[1]:
            raise ConfigError("band_hz", f"must be [low, high] with 0 <= low < high, got {list(lo_hi)!r}")


# --------------------------------------------------------------------------- the algorithm
@dataclass(frozen=True, kw_only=True)
class Identification(Section):
    source: Literal["identify", "file", "config"] = param("identify", "where P_gu comes from")
    file: str = param("", "P_gu JSON or an earlier run's MCAP (source = 'file')")
    p_gu: Matrix = param((), "P_gu given directly (source = 'config')")
    amplitude_m: float = param(1e-3, "probe amplitude of the actuator demand", unit="m", gt=0)
    settle_s: float = param(30.0, "settling time before recording, per input", unit="s", ge=0)
    record_s: float = param(20.0, "recording time, per input", unit="s", gt=0)
    error_gain: float = param(1.0, "what-if: the adaptation uses P_gu with |H_u| times this (robustness "
                                   "studies; 1: as identified)", gt=0)
    error_phase_deg: float = param(0.0, "what-if: ... and the phase of H_u shifted by this (0: as identified)",
                                   unit="deg", ge=-180, le=180)

    def check(self) -> None:
        if self.source == "file" and not self.file:
            raise ConfigError("file", "required when identification.source = 'file'")
        if self.source == "file" and not pathlib.Path(self.file).is_file():
            raise ConfigError("file", f"no such file '{self.file}'")


@dataclass(frozen=True, kw_only=True)
class Adaptation(Section):
    n_harmonics: int = param(1, "harmonics in the basis, Omega_k = k Omega_0", ge=1)
    mu_init: float = param(10.0, "initial normalized adaptation gain", unit="1/s", gt=0)
    hold_after_glitch_s: float = param(0.0, "after a glitch of the link (rig samples without a measurement, a "
                                       "target that held its demand) hold theta, a_mu and a_gamma this long "
                                       "(0: never, the paper's algorithm)", unit="s", ge=0)
    hold_share_max: float = param(0.5, "largest long-run share of held ticks", ge=0, lt=1)


@dataclass(frozen=True, kw_only=True)
class Algorithm1(Section):
    """The step sizes, exponents and limit of Algorithm 1 (names as in Table 2)."""

    da_mu_down: float = param(0.001, "step of a_mu down on a violation", ge=0, le=1)
    b_mu: float = param(10.0, "exponent b_mu (Eq. 14)", gt=0)
    da_gamma_up: float = param(0.01, "step of a_gamma up on a violation", ge=0, le=1)
    da_gamma_down: float = param(0.001, "step of a_gamma down when passive", ge=0, le=1)
    gamma_max: float = param(1.0, "maximum regularization factor (Eq. 15)", ge=0)
    b_gamma: float = param(2.0, "exponent b_gamma (Eq. 15)", ge=1)
    p_lim: float = param(-1.0, "power-generation limit P_lim (Eq. 13)", unit="W", lt=0)
    energy_limit_j: float = param(-INF, "beyond the paper: a tick is also a violation while the leaky energy "
                                        "inflow E_obs is below this (-inf: off, Algorithm 1 as published)",
                                  unit="J", lt=0, inf_ok=True)
    energy_leak_s: float = param(1.0, "time constant of the leaky energy observer, "
                                      "E_obs[k] = exp(-dt/energy_leak_s) E_obs[k-1] + P_in dt", unit="s", gt=0)


@dataclass(frozen=True, kw_only=True)
class SupervisorParams(Algorithm1):
    """Parameters of Algorithm 1 with the initial gain (Eq. 14): what :mod:`controller.supervisor` takes.

    Table 2 of the paper: ``SupervisorParams(mu_init=10, b_mu=10,
    da_mu_down=0.001, da_gamma_up=0.01, da_gamma_down=0.001, gamma_max=1,
    b_gamma=2, p_lim=-1)``.
    """

    mu_init: float = param(10.0, "initial (and largest) normalized adaptation gain (Eq. 14)", unit="1/s", gt=0)


@dataclass(frozen=True, kw_only=True)
class Supervisor(Algorithm1):
    enabled: bool = param(True, "power-flow supervision (Algorithm 1) on/off")

    def params(self, mu_init: float) -> SupervisorParams:
        """The supervisor's parameter record with ``mu_init`` [1/s] from ``[adaptation]``."""
        return SupervisorParams(mu_init=mu_init, **{k: getattr(self, k) for k in _ALGORITHM1})


_ALGORITHM1 = tuple(Algorithm1.__dataclass_fields__)


@dataclass(frozen=True, kw_only=True)
class PeakFilter(Section):
    enabled: bool = param(True, "peak filter at the actuator input (section 4)")
    q: float = param(10.0, "quality factor of each band", gt=0)


@dataclass(frozen=True, kw_only=True)
class GapRate(Section):
    cutoff_hz: float = param(0.0, "low pass on the differentiated gap (0: none)", unit="Hz", ge=0)


@dataclass(frozen=True, kw_only=True)
class Reidentify(Section):
    """Beyond the paper, off by default: re-identify P_gu online when the supervisor has stopped a useless test.

    Triggered when mu has been below ``mu_rel`` mu_init and the gap amplitude (half its peak-to-peak
    over an excitation period) above ``gap_rel`` y_amp^VIR for ``after_s``: theta is frozen, the gap
    is recorded without and then with a probe on top of the running feedforward (one segment per
    interface input, ``settle_s`` then ``record_s`` each), H_u is the difference of the fitted
    harmonics over the probe amplitude, and the adaptation resumes under the same supervisor from
    a fresh, reduced mu: ``mu_restart_rel`` mu_init (a_mu = mu_restart_rel^(1/b_mu), a_gamma = 0).
    A changed rig's unsupervised border can lie far below mu_init (drive.kp_pos 190 -> 60 on the
    rig of section 5 at 10 Hz: between 0.01 and 0.03 mu_init), and a restart past it throws theta
    off before the supervisor takes mu down again. It is not tried when the probe could take the
    demand past the rig's limit, and at most ``max_attempts`` times.

    After the restart a bounded grace: for ``grace_s`` a violation does not lower a_mu (it is
    counted, a_gamma rises as ever), as long as the gross energy the transfer system has put out
    since the restart, ``E_out = integral max(0, -P_in) dt`` (inflow never offsets it), stays within
    ``grace_energy_j``. Once the gap mistracks after a change, its own outflow keeps P_in near P_lim
    and Algorithm 1 would take mu to 0 within tens of ms, long before the filter can close the gap;
    the budget caps what the grace can let out (a net integral let inflow pay for outflow: spring
    x1.6 restarted at mu_init went unsafe after the grace), and the host's interlocks stay as they are.
    """

    enabled: bool = param(False, "online re-identification of P_gu")
    mu_rel: float = param(0.05, "trigger: mu below this share of mu_init ...", gt=0, le=1)
    gap_rel: float = param(0.2, "... and the gap amplitude above this many y_amp^VIR ...", gt=0)
    after_s: float = param(2.0, "... for this long", unit="s", gt=0)
    amplitude_m: float = param(1e-3, "probe amplitude per harmonic, on top of the feedforward", unit="m", gt=0)
    settle_s: float = param(1.0, "settling time per segment (baseline, then each input)", unit="s", gt=0)
    record_s: float = param(1.0, "recording time per segment", unit="s", gt=0)
    max_attempts: int = param(1, "re-identifications per run at most", ge=1)
    mu_restart_rel: float = param(0.01, "after a re-identification, Algorithm 1 restarts at mu = this share of "
                                  "mu_init (a_mu = mu_restart_rel^(1/b_mu), a_gamma = 0; 1: at mu_init)",
                                  gt=0, le=1)
    grace_s: float = param(2.0, "after a re-identification, a power violation does not lower a_mu for this "
                           "long, while the gross energy put out since the restart stays within grace_energy_j "
                           "(0: no grace)", unit="s", ge=0)
    grace_energy_j: float = param(0.2, "the gross energy the transfer system may put out during the grace, "
                                  "E_out = integral of max(0, -P_in) dt from the restart (outflow only, "
                                  "never offset by inflow); past it the normal violation test applies at "
                                  "once", unit="J", gt=0)


# --------------------------------------------------------------------------- [compensator]
@dataclass(frozen=True, kw_only=True)
class HarmonicParams(Section):
    """The paper's adaptive harmonic feedforward filter (Eqs. 7-11) and its power-flow supervisor
    (Algorithm 1): its settings are the tables [adaptation], [supervisor], [peak_filter] and [reidentify]."""


@dataclass(frozen=True, kw_only=True)
class NoneParams(Section):
    """No compensation: the demand is the virtual interface displacement as it is, ``u = y_vir``."""


@dataclass(frozen=True, kw_only=True)
class GainParams(Section):
    """A constant amplitude factor, ``u = gain y_vir`` (the worked example of docs/compensators.md)."""

    gain: float = param(1.0, "u = gain y_vir", gt=0)


_DELAY_SOURCE = ("the delay estimate: 'identify' from the identification phase's demand -> y_exp "
                 "response at the excitation frequency, 'given' = delay_s")


@dataclass(frozen=True, kw_only=True)
class PolynomialParams(Section):
    """Polynomial forward prediction of the demand over a constant delay (Horiuchi et al. 1999)."""

    order: int = param(3, "order of the extrapolating polynomial (Horiuchi et al.: 3)", ge=1, le=3)
    delay_source: Literal["identify", "given"] = param("identify", _DELAY_SOURCE)
    delay_s: float = param(0.0, "the delay estimate when delay_source = 'given'", unit="s", ge=0)
    delay_scale: float = param(1.0, "the delay predicted over is the estimate times this", gt=0)
    step_s: float = param(0.0, "spacing of the past samples the polynomial passes through (0: one control "
                               "period; rounded to whole periods)", unit="s", ge=0)


@dataclass(frozen=True, kw_only=True)
class AtsParams(Section):
    """The adaptive time series compensator (Chae, Kazemibidokhti and Ricles 2013).

    ``u = a0 y_vir + a1 y_vir' + a2 y_vir''``; ``a0, a1, a2`` by least squares over a moving window
    from the measured displacement and the command, bounded and rate-limited; they start at
    ``1, tau, tau^2 / 2`` with ``tau`` the delay estimate.
    """

    delay_source: Literal["identify", "given"] = param("identify", _DELAY_SOURCE + " (the initial a1)")
    delay_s: float = param(0.0, "the delay estimate when delay_source = 'given'", unit="s", ge=0)
    window_s: float = param(1.0, "moving window of the least-squares fit", unit="s", gt=0)
    skip: int = param(16, "the window holds every skip-th sample; derivatives by central differences over "
                          "skip samples", ge=1)
    threshold_m: float = param(1e-4, "the coefficients update only while the RMS measured displacement "
                                     "over the window exceeds this", unit="m", ge=0)
    filter_hz: float = param(0.0, "second-order Butterworth low pass on the measured displacement and the "
                                  "command before the fit (0: none)", unit="Hz", ge=0)
    a0_range: tuple[float, ...] = param((0.5, 2.0), "[lowest, highest] a0 (amplitude factor)")
    a1_range: tuple[float, ...] = param((0.0, 0.05), "[lowest, highest] a1", unit="s")
    a2_range: tuple[float, ...] = param((0.0, 1.25e-3), "[lowest, highest] a2", unit="s^2")
    max_rate: tuple[float, ...] = param((2.0, 0.05, 0.001), "largest rate of change of a0, a1, a2",
                                        unit="1/s, s/s, s^2/s")

    def check(self) -> None:
        for name in ("a0_range", "a1_range", "a2_range"):
            r = getattr(self, name)
            if len(r) != 2 or not r[0] <= r[1]:
                raise ConfigError(name, f"must be [lowest, highest] with lowest <= highest, got {list(r)!r}")
        if len(self.max_rate) != 3 or min(self.max_rate) < 0:
            raise ConfigError("max_rate", f"must be three rates >= 0 (a0, a1, a2), got {list(self.max_rate)!r}")


#: the parameter table of each compensator kind (``compensator.kind``); docs/compensators.md adds one
COMPENSATOR_PARAMS = {"harmonic": HarmonicParams, "none": NoneParams, "gain": GainParams,
                      "polynomial": PolynomialParams, "ats": AtsParams}


@dataclass(frozen=True, kw_only=True)
class Passivity(Section):
    """The time-domain passivity observer and controller (Ryu and Hannaford) at the virtual interface.

    ``E_obs`` integrates ``P_in = lambda . g'`` and the controller's own dissipation; while it is
    negative the virtual component gets a damper ``-alpha y_vir'`` with the ``alpha`` that brings it
    back to zero (at most ``alpha_max``). Any compensator kind may have it.
    """

    enabled: bool = param(False, "the passivity observer and controller")
    alpha_max: float = param(100.0, "largest damping the controller adds at the virtual interface",
                             unit="N s/m", gt=0, inf_ok=True)


@dataclass(frozen=True, kw_only=True)
class Compensator(Section):
    """What computes the actuator demand u from the virtual interface displacement (docs/compensators.md)."""

    kind: Literal[tuple(COMPENSATOR_PARAMS)] = param(
        "harmonic", "harmonic: the paper's filter (its tables [adaptation], [supervisor], ...); none: u = y_vir; "
                    "gain; polynomial: Horiuchi's prediction; ats: Chae et al.'s adaptive time series")
    params: HarmonicParams | NoneParams | GainParams | PolynomialParams | AtsParams = param(
        doc="parameters of the compensator (the table of compensator.kind's kind)", variants=COMPENSATOR_PARAMS,
        by="kind")
    passivity: Passivity = section(Passivity, "the passivity observer and controller, on top of any kind")


# --------------------------------------------------------------------------- safety, time, log
@dataclass(frozen=True, kw_only=True)
class Safety(Section):
    position_m: float = param(INF, "host interlock on |y_exp|", unit="m", gt=0, inf_ok=True)
    force_n: float = param(INF, "host interlock on |lambda|", unit="N", gt=0, inf_ok=True)
    velocity_m_s: float = param(INF, "host interlock on |gap_rate|", unit="m/s", gt=0, inf_ok=True)
    energy_out_j: float = param(INF, "host interlock on the energy the transfer system puts out, -E_in",
                                unit="J", gt=0, inf_ok=True)


@dataclass(frozen=True, kw_only=True)
class Realtime(Section):
    spin_s: float = param(200e-6, "spin this long before each deadline", unit="s", ge=0)
    max_consecutive_overruns: int = param(50, "stop safely after this many late ticks in a row", ge=1)
    cpu: int = param(-1, "pin the real-time run to this CPU (-1: no pinning; a CPU the process may not use "
                         "leaves it unpinned, and the log says so)", ge=-1)


@dataclass(frozen=True, kw_only=True)
class Log(Section):
    enabled: bool = param(True, "write the MCAP log")
    backlog_mb: int = param(256, "in real time: hold up to this much of the log in the loop's process when the "
                                 "writer falls behind, rather than stall the loop (0: the loop waits)", unit="MiB", ge=0)


# --------------------------------------------------------------------------- [target]: rig serve
@dataclass(frozen=True, kw_only=True)
class TargetFaults(Section):
    """Faults the emulated target injects into its link (for tests). Probabilities per packet."""

    seed: int = param(0, "seed of the fault injection", ge=0)
    drop: float = param(0.0, "drop outgoing packets", ge=0, le=1)
    drop_in: float = param(0.0, "drop incoming packets", ge=0, le=1)
    dup: float = param(0.0, "send outgoing packets twice", ge=0, le=1)
    reorder: float = param(0.0, "hold an outgoing measurement back and send it after the next one", ge=0, le=1)
    late: float = param(0.0, "delay an outgoing measurement by late_s", ge=0, le=1)
    late_s: float = param(0.002, "delay of a late measurement", unit="s", ge=0)
    garbage: float = param(0.0, "after a measurement, also send a garbage datagram", ge=0, le=1)
    foreign: float = param(0.0, "after a measurement, also send one of another session", ge=0, le=1)
    outages: Matrix = param((), "[[start_s, duration_s], ...] after the session's first ENABLE: nothing "
                                "sent or received (a pulled cable)", unit="s")

    def check(self) -> None:
        for i, row in enumerate(self.outages):
            if len(row) != 2 or not (row[0] >= 0 and row[1] > 0):
                raise ConfigError(f"outages[{i}]", f"must be [start_s >= 0, duration_s > 0], got {list(row)!r}")

    @property
    def active(self) -> bool:
        return bool(self.drop or self.drop_in or self.dup or self.reorder or self.late or self.garbage
                    or self.foreign or self.outages)


@dataclass(frozen=True, kw_only=True)
class Target(Section):
    """The HIL target's own settings (``rig serve``): watchdog, ramps, limits, faults.

    Its limits are the tighter of these and the rig's own ``[rig.limits]``.
    """

    watchdog_s: float = param(0.020, "no valid command for this long while enabled: ramp to the hold "
                                     "position and disable (a host may ask for less)", unit="s", gt=0)
    ramp_s: float = param(0.1, "ramp time to the hold position (DISABLE, BYE, trips)", unit="s", gt=0)
    session_timeout_s: float = param(5.0, "end a session after this long without a packet from the host",
                                     unit="s", gt=0)
    extrapolate_s: float = param(0.005, "project a late or missing command (the parabola through three "
                                        "recent commands, else the slope of the last two; "
                                        "docs/hil-protocol.md R4) for at most this long (0: never)", unit="s", ge=0)
    timing: Literal["realtime", "stepped"] = param(
        "realtime", "'realtime': sample every dt on the target's clock (the clock master); 'stepped': while "
                    "enabled, take each sample once the host has answered the last one, within the watchdog "
                    "(docs/hil-protocol.md R35: the link and its delay without the machine's timing)")
    spin_s: float = param(200e-6, "pacer spin before each deadline", unit="s", ge=0)
    cpu: int = param(-1, "pin rig serve to this CPU (-1: no pinning; a CPU it may not use leaves it "
                         "unpinned, and it says so)", ge=-1)
    max_consecutive_overruns: int = param(100, "trip after this many late samples in a row", ge=1)
    position_m: float = param(0.05, "|position| limit", unit="m", gt=0, inf_ok=True)
    velocity_m_s: float = param(5.0, "|velocity| limit (differenced position)", unit="m/s", gt=0, inf_ok=True)
    force_n: float = param(5000.0, "|force| limit", unit="N", gt=0, inf_ok=True)
    demand_rate_m_s: float = param(10.0, "|demand step| / dt limit", unit="m/s", gt=0, inf_ok=True)
    faults: TargetFaults = section(TargetFaults, "fault injection (tests)")
    ramp_max_s: float = param(1.0, "longest ramp a DISABLE may ask for: a longer one is cut to this "
                                   "(at least ramp_s)", unit="s", gt=0)

    def check(self) -> None:
        if self.ramp_max_s < self.ramp_s:
            raise ConfigError("ramp_max_s", f"must be at least ramp_s = {self.ramp_s} s, got {self.ramp_max_s}")


# --------------------------------------------------------------------------- the whole test
@dataclass(frozen=True, kw_only=True)
class TestConfig(Section):
    """A hybrid test: every table of the TOML file."""

    __test__ = False     # not a pytest test class

    run: Run = section(Run)
    rig: RigConfig = section(RigConfig)
    virtual: Virtual = section(Virtual)
    excitation: Excitation = section(Excitation)
    identification: Identification = section(Identification)
    adaptation: Adaptation = section(Adaptation)
    supervisor: Supervisor = section(Supervisor)
    reidentify: Reidentify = section(Reidentify, "online re-identification of P_gu (beyond the paper)")
    compensator: Compensator = section(Compensator, "what computes the demand from y_vir (docs/compensators.md)")
    peak_filter: PeakFilter = section(PeakFilter)
    gap_rate: GapRate = section(GapRate)
    safety: Safety = section(Safety)
    realtime: Realtime = section(Realtime)
    log: Log = section(Log)
    target: Target = section(Target)

    def check(self) -> None:
        n = self.virtual.n_dof
        if len(self.excitation.amplitude_n) != n:
            raise ConfigError("excitation.amplitude_n", f"needs {n} entries (one per virtual DOF), "
                                                         f"got {len(self.excitation.amplitude_n)}")
        ident = self.identification
        if ident.source == "config":
            n_theta = self.n_theta
            P = np.asarray(ident.p_gu, dtype=float)
            if P.shape != (n_theta, n_theta):
                raise ConfigError("identification.p_gu", f"must be {n_theta}x{n_theta} for "
                                  f"{self.adaptation.n_harmonics} harmonic(s), got shape {P.shape}")
        dt = self.run.dt
        f_max = self.excitation.frequency_hz * self.adaptation.n_harmonics
        if f_max >= 0.5 / dt:
            raise ConfigError("excitation.frequency_hz", f"highest harmonic {f_max} Hz is above the "
                                                          f"Nyquist frequency {0.5 / dt} Hz of run.dt = {dt}")
        if self.excitation.kind == "random" and self.excitation.band_hz[1] >= 0.5 / dt:
            raise ConfigError("excitation.band_hz", f"the band's top {self.excitation.band_hz[1]} Hz is above the "
                                                     f"Nyquist frequency {0.5 / dt} Hz of run.dt = {dt}")
        if self.compensator.kind != "harmonic" and self.reidentify.enabled:
            raise ConfigError("reidentify.enabled", "re-identifies the harmonic filter's P_gu: only for "
                                                    f"compensator.kind = 'harmonic', got {self.compensator.kind!r}")

    @property
    def n_theta(self) -> int:
        """Length of the filter's parameter vector, 2 n_harmonics n_iface."""
        return 2 * self.adaptation.n_harmonics * self.virtual.n_iface

    @property
    def omega0(self) -> float:
        """Excitation angular frequency [rad/s]."""
        return 2 * math.pi * self.excitation.frequency_hz
