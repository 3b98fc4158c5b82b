"""The daemon's lifecycle: configure, activate, deactivate (as ros2_control's).

`Daemon.configure` builds the robot (`robotd.robot.build_robot`: count sources,
sampler, motors, control core), the command gate (`robotd.gate`) and the Zenoh side
(`robotd.telemetry`); `activate` starts the control and estimator threads
(`robotd.loops`) and tells systemd READY; `deactivate` stops them, zeroes the motors,
publishes the last status and releases everything. `run` does the three with the main
thread supervising in between: signals, status at 1 Hz and on change, a stalled
control loop, a thread that died. The motors are zeroed on every exit path and the
reason is written down (``status.stop_reason``, the log).

The daemon knows nothing of simulation: a simulator comes in as a pin factory and a
``before_sample`` callable (see `robotd.robot.build_robot`).
"""

from __future__ import annotations

import signal
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from types import FrameType
from typing import Any

from robotd import messages
from robotd.config import Config
from robotd.errors import RobotdError
from robotd.gate import CommandGate, start_trial_command
from robotd.health import Health
from robotd.logs import logger, throttle
from robotd.loops import ControlLoop, EstimatorLoop, realtime, ros2_bridge
from robotd.sdnotify import Notifier
from robotd.stopper import MotorStopper
from robotd.supervisor import Supervisor
from robotd.timing import LoopStats
from robotd.trialexit import TrialExit

_log = logger("daemon")

#: Longest wait for Zenoh's session close on the way out, s (SIGTERM to exit within 2 s).
CLOSE_BUDGET_S = 0.5


class Daemon:
    """One robotd process: `run` until a signal, a fault, or the end of its start trial.

    ``pin_factory`` defaults to ``make_pin_factory(cfg.hardware)`` (then closed here);
    ``before_sample(now_s)`` runs before each period's counts are read. ``start_trial``
    starts the paper's trial at once (``trial_duration_s``, default ``sim.duration_s``);
    ``exit_after_trial`` stops the daemon when it ends. ``clock`` and ``sleep`` are the
    control loop's monotonic clock and wait (default `time.monotonic`, the stop event's).
    """

    def __init__(
        self,
        cfg: Config,
        *,
        pin_factory: Any = None,
        before_sample: Callable[[float], object] | None = None,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        start_trial: bool = False,
        trial_duration_s: float | None = None,
        exit_after_trial: bool = False,
        notifier: Notifier | None = None,
        debug: bool = False,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], object] | None = None,
        gyro: Any = None,
    ) -> None:
        self.cfg = cfg
        #: the yaw-rate sensor (`robotd.gyro.YawRateSensor`) with ``gyro.enabled``; None =
        #: opened from ``gyro.*`` in `configure` (and calibrated with the robot still)
        self.gyro = gyro
        self.name = cfg.robot.name
        self.listen, self.connect = tuple(listen), tuple(connect)
        self.start_trial = start_trial
        self.trial_duration_s = trial_duration_s
        self.exit_after_trial = exit_after_trial
        self.notifier = notifier if notifier is not None else Notifier()
        self.debug = debug
        self._factory = pin_factory
        self._own_factory = pin_factory is None  # made here, so closed here
        self._before_sample = before_sample
        self._clock, self._sleep = clock, sleep
        self.stats = LoopStats()
        self.health = Health(cfg, self.stats, clock=clock)
        self.exit_code = 0
        self._stop = threading.Event()
        self._signal: str | None = None  # set by `on_signal`, acted on by the main thread
        self._trial_exit = TrialExit(exit_after_trial, self.request_stop)
        self.robot: Any = None
        self.gate = CommandGate(cfg, on_stop=self._stop_now)
        #: zeroes the motors for the Zenoh callbacks (a stop, a name conflict), which never block
        self._stopper = MotorStopper(self._zero_motors, priority=cfg.control.realtime_priority)
        self.health.gate = self.gate
        self.telemetry: Any = None
        self.session: Any = None
        self._control: ControlLoop | None = None
        self._estimator: EstimatorLoop | None = None
        self._threads: list[threading.Thread] = []
        #: control and estimator: the supervisor fails the daemon when one ends (not the ros2 bridge)
        self._essential: list[threading.Thread] = []
        #: True when `deactivate` gave up waiting for Zenoh's session close.
        self.session_left_open = False
        self.name_guard: Any = None

    @property
    def core(self) -> Any:
        return self.robot.core if self.robot is not None else None

    @property
    def motors(self) -> Any:
        return self.robot.motors if self.robot is not None else None

    # -- lifecycle ---------------------------------------------------------------------

    def configure(self) -> None:
        """Check the start trial, open pins and the Zenoh session; nothing moves yet."""
        from robotd.config import to_dict
        from robotd.transport import open_session

        trial = start_trial_command(self.cfg, self.trial_duration_s) if self.start_trial else None
        self._build_robot()
        if self.cfg.gyro.enabled and self.gyro is None:
            from robotd.robot import open_gyro

            self.gyro = open_gyro(self.cfg)  # the motors are zeroed: the robot stands still
        self.session = open_session(self.cfg.zenoh, listen=self.listen, connect=self.connect)
        from robotd.identity import NameGuard

        self.name_guard = NameGuard(self.session, self.name, self._name_conflict)
        self.name_guard.check()  # NameConflict (exit 2) before anything is declared
        from robotd.telemetry import Telemetry

        self.telemetry = Telemetry(
            self.session,
            self.name,
            self.cfg.geometry.wheels,
            self.cfg.filter.kinds,
            config=to_dict(self.cfg),
            on_command=self.gate.submit,
            on_bad_command=self.gate.count_rejected,
            status=lambda: self.health.status(),
        )
        self.name_guard.watch()
        if self.cfg.ros2.enabled:
            from robotd.ros2.rmw import gid

            gid("probe")  # a clear one-line error now if the ros2 extra is missing
        if trial is not None:
            self.gate.admit(trial)

    def _build_robot(self) -> None:
        """The pins, count sources, motors (zeroed) and control core (`build_robot`)."""
        from robotd.robot import build_robot

        if self._factory is None:
            from robotd.pins import make_pin_factory

            self._factory = make_pin_factory(self.cfg.hardware)
        self.robot = build_robot(self.cfg, self._factory, before_sample=self._before_sample)
        self.health.core = self.robot.core
        from robotd.sources import resolve_source

        _log.info(f"encoder counts from the {resolve_source(self.cfg, self._factory)} source")

    def activate(self) -> None:
        """Start the estimator and control threads; READY=1 to systemd."""
        cfg = self.cfg
        self._estimator = EstimatorLoop(cfg, self.telemetry, self._fail)
        self.health.estimator = self._estimator
        self._control = ControlLoop(
            cfg, self.robot.core, self.gate, self.telemetry, self._estimator,
            stop=self._stop, fail=self._fail, reason=lambda: self.health.stop_reason,
            on_period=self._trial_exit.after_period, record=self._record, watchdog=self.notifier.watchdog,
            stats=self.stats, zero=self._zero_motors, clock=self._clock, sleep=self._sleep,
            gyro=self.gyro,
        )  # fmt: skip
        self._warm_up()
        self._stopper.start()
        targets: list[tuple[str, Callable[[], object]]] = [
            ("estimator", self._estimator.run),
            ("control", self._control.run),
        ]
        if cfg.ros2.enabled:
            targets.append(("ros2", lambda: ros2_bridge(cfg, self.session, self._stop)))
        for name, target in targets:
            t = threading.Thread(target=target, name=f"robotd-{name}", daemon=True)
            t.start()
            self._threads.append(t)
            if name != "ros2":
                self._essential.append(t)
        self.notifier.ready(f"robot {self.name}: {len(cfg.geometry.wheels)} wheels, Zenoh up")
        _log_start(cfg)

    def _warm_up(self) -> None:
        """Pay before the loop's first deadline what the first period would pay on a slow
        CPU. `EstimatorLoop` has built the filters and run a throwaway step. Here: the
        first publish (a status), and ``before_sample`` brought up to now (the simulated
        robot would otherwise integrate the whole set-up time in the first period)."""
        self.telemetry.status(self.health.status())
        if self._before_sample is not None:
            self._before_sample(self._clock())

    def deactivate(self) -> None:
        """Stop the threads, zero the motors, publish the last status, release everything."""
        self._zero_motors()
        self._stop.set()
        self.health.stopped = True
        for t in reversed(self._threads):  # control, then estimator
            t.join(timeout=1.0)
        self._stopper.close()
        self._zero_motors()
        self.notifier.stopping()
        if self.telemetry is not None:
            try:
                if self.health.errors or (self.core is not None and self.core.faults):
                    self.telemetry.status(self.health.status("fault"))
                self.telemetry.status(self.health.status("stopped"))
                time.sleep(0.1)  # let the last samples leave before the links close
            except Exception as e:
                _log.warning(f"final status not published: {e}")
            self.telemetry.close()
        if self.name_guard is not None:
            self.name_guard.close()
        self._zero_motors()  # a stop failure is recorded here, before the release
        from robotd.robot import release_hardware

        release_hardware(self.robot, self.gyro, self._factory if self._own_factory else None)
        if self.session is not None:
            from robotd.transport import close_within

            self.session_left_open = not close_within(self.session, CLOSE_BUDGET_S)
        self.notifier.close()
        if self._threads:
            _log.info(f"stopped ({self.health.stop_reason}), exit {self.exit_code}")

    def run(self) -> int:
        """configure, activate, supervise until stopped, deactivate; returns the exit code."""
        try:
            self.configure()
            self._take_signal()  # a signal during set-up: the threads stop at once
            self.activate()
            realtime(self.cfg.control.realtime_priority)  # the main thread takes the GIL too
            Supervisor(
                self.cfg, health=self.health, telemetry=self.telemetry, core=self.core,
                control=self._control, threads=self._essential, stop=self._stop,
                take_signal=self._take_signal, fail=self._fail, clock=self._clock,
            ).run()  # fmt: skip
        except BaseException as e:
            if isinstance(e, (KeyboardInterrupt, SystemExit)):
                self.request_stop("interrupted")
            elif self.telemetry is None:
                raise  # set-up failed: the CLI prints the error; the finally stops motors
            else:
                self._fail("main", e)
        finally:
            self.deactivate()
        return self.exit_code

    # -- stopping (any thread) ---------------------------------------------------------

    def request_stop(self, reason: str, exit_code: int = 0) -> None:
        """Stop the daemon (any thread, not a signal handler): motors are zeroed at once."""
        if not self._stop.is_set():
            self.health.stop_reason = reason
            self.exit_code = max(self.exit_code, exit_code)
        self._zero_motors()
        self._stop.set()
        self.health.stopped = True

    def on_signal(self, signum: int, _frame: FrameType | None = None) -> None:
        """SIGTERM/SIGINT handler: only records the signal; the main thread stops within 50 ms.

        A handler runs between two bytecodes of the main thread, which may hold the stop
        event's or the motors' lock at that instant (a second signal arriving while the
        first is handled does): taking either here would deadlock, so it takes none.
        """
        if self._signal is None:  # the first signal names the stop
            self._signal = signal.Signals(signum).name

    def submit(self, key: str, payload: bytes) -> messages.Command | None:
        """Validate and queue a command as if it came over Zenoh (`CommandGate.submit`)."""
        return self.gate.submit(key, payload)

    def _name_conflict(self, text: str) -> None:
        """Another daemon runs under this name (Zenoh's callback thread): say so in the log
        and in ``status.faults`` (state ``fault``), and stop the motors (`_stop_now`), since
        commands meant for either robot now move both."""
        self.health.error(text)
        _log.error(
            f"{text}; motors stopped, rename one of them", extra=throttle(f"conflict:{text}")
        )
        self._stop_now("name conflict")

    def _stop_now(self, reason: str) -> None:
        """A stop from a Zenoh callback: mode 'stopped' now, the motors zeroed by the
        stopper thread at once (the callback never waits on the hardware)."""
        if self.core is not None:
            self.core.halt(reason)
            self._stopper.request()

    def _take_signal(self) -> bool:
        """In the main thread: turn a recorded signal into `request_stop`; True if there was one."""
        if self._signal is None:
            return False
        self.request_stop(self._signal)
        return True

    def _zero_motors(self) -> None:
        """``motors.stop()`` that never raises: a failure (pins gone, pigpiod dead) is recorded
        as a fault, makes the exit code 1 and is logged; the caller's stop path goes on."""
        if self.motors is None:
            return
        try:
            self.motors.stop()
        except Exception as e:
            text = f"motors: stop failed: {type(e).__name__}: {e}"
            self.health.error(text)
            self.exit_code = max(self.exit_code, 1)
            _log.error(
                f"{text} (ExecStopPost=robotd stop-motors drives the pins low)",
                extra=throttle("zero"),
            )

    def _fail(self, where: str, exc: BaseException) -> None:
        """An exception in a loop: zero the motors, record it, stop with a non-zero exit."""
        self._zero_motors()
        text = f"{where}: {type(exc).__name__}: {exc}"
        self.health.error(text)
        _log.error(f"error in {text}; motors zeroed")
        if self.debug and not isinstance(exc, RobotdError):
            traceback.print_exception(exc)
        self.request_stop(f"error: {where}", exit_code=1)

    # -- the control thread's rules ------------------------------------------------------

    def _record(self, sample: Any) -> None:
        self.health.last_sample = sample


def _log_start(cfg: Config) -> None:
    """The start-up line (rate, filters, model, commands), and a warning for a gyro that
    the model does not use (it is still read and published: a replay can use it)."""
    _log.info(
        f"running at {cfg.control.rate_hz:g} Hz, filters {', '.join(cfg.filter.kinds)} "
        f"(model {cfg.filter.model}); commands {'enabled' if cfg.commands.enabled else 'disabled'}"
    )
    ss = cfg.filter.skid_steer
    fitted = type(ss)()
    if (
        cfg.filter.model == "skid_steer"
        and cfg.hardware.pin_factory != "mock"
        and (ss.soft_slip_m_s, ss.side_slip_gain_m_s)
        == (fitted.soft_slip_m_s, fitted.side_slip_gain_m_s)
        and (ss.soft_slip_m_s > 0 or ss.side_slip_gain_m_s > 0)
    ):
        _log.warning(
            "filter.skid_steer: the traction-demand correction uses the gains fitted in "
            f"simulation (soft_slip_m_s {ss.soft_slip_m_s:g}, side_slip_gain_m_s "
            f"{ss.side_slip_gain_m_s:g}) and control.feedforward {cfg.control.feedforward:g}: "
            "measure the feedforward on this robot (docs/filters.md) or set both gains to 0"
        )
    if cfg.gyro.enabled and cfg.filter.model != "skid_steer":
        _log.warning(
            f"gyro.enabled: the yaw rate is recorded but filter.model {cfg.filter.model} "
            "does not use it (--set filter.model=skid_steer)"
        )
