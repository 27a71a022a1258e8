"""Node health on ``/diagnostics``: counters, latency statistics and the OK/WARN/ERROR rules.

Every GeoCond node owns one :class:`NodeHealth`, counts what happens to its inputs
(``received``, ``published``, ``rejected`` with the reason naming the field, ``dropped``),
records per-item latency, and publishes a ``diagnostic_msgs/DiagnosticArray`` periodically
(:func:`attach_diagnostics`). ``NodeHealth`` itself needs only the ``diagnostic_msgs`` types and
is thread-safe (nodes may run multi-threaded executors).

Level rules of :meth:`NodeHealth.status` (evaluated per report *period*, i.e. on the changes
since the previous report, so a transient problem clears after one clean period):

* **ERROR** if a fatal condition is set (:meth:`NodeHealth.set_error`, e.g. a model that does
  not load), or if inputs arrived this period and *every* one was rejected, or if the p99
  latency exceeds ``error_latency_ms`` (when set);
* **WARN** if anything was rejected or dropped this period, or the median latency exceeds
  ``warn_latency_ms`` (when set), or nothing was received for ``stale_after_s`` seconds (when
  set, once the node has run that long), or a warning is set (:meth:`NodeHealth.set_warning`);
* **OK** otherwise.

Independently of the report period, a sliding window of the last ``ratio_window_s`` seconds
(default 30) judges the share of inputs that were rejected or dropped, once at least
``ratio_min_inputs`` (default 10) arrived in it: **ERROR** when ``>= error_ratio`` (default 0.5:
a node that rejects or drops most of what it receives -- e.g. a predictor whose every batch
fails, two messages each), **WARN** when ``>= warn_ratio`` (default 0.25). So a burst of bad
input keeps the node WARN / ERROR for the window's length, not just for one report period.

Latency statistics are the median and the 99th percentile (numpy's linear interpolation) of
the last ``window`` samples, in milliseconds.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from contextlib import contextmanager
from typing import Any, Callable, Iterator, Mapping

import numpy as np

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

__all__ = ["NodeHealth", "LEVEL_NAMES", "OK", "WARN", "ERROR", "STALE", "attach_diagnostics", "level_of"]

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR
STALE = DiagnosticStatus.STALE
LEVEL_NAMES: Mapping[bytes, str] = {OK: "OK", WARN: "WARN", ERROR: "ERROR", STALE: "STALE"}

_COUNTERS = ("received", "published", "rejected", "dropped")


def level_of(status: Any) -> int:
    """Integer level (0 OK, 1 WARN, 2 ERROR, 3 STALE) of a ``DiagnosticStatus`` (bytes or int level)."""
    lv = status.level
    return lv[0] if isinstance(lv, (bytes, bytearray)) else int(lv)


class NodeHealth:
    """Counters, latency window and the diagnostic status of one node.

    Args:
        name: status name (e.g. the node's fully qualified name ``/geocond/predictor``).
        hardware_id: ``DiagnosticStatus.hardware_id`` (free text, e.g. the host or device).
        window: number of latency samples kept (bounded memory).
        warn_latency_ms: median latency above this -> WARN (``None`` = no rule).
        error_latency_ms: p99 latency above this -> ERROR (``None`` = no rule).
        stale_after_s: no input for this long -> WARN (``None`` = no rule; for nodes that
            must receive a stream, e.g. the predictor).
        clock: monotonic time source in seconds (injectable for tests).
        ratio_window_s: length of the sliding window of the rejected-or-dropped share (seconds).
        ratio_min_inputs: inputs the window needs before the share is judged.
        warn_ratio / error_ratio: share of rejected + dropped inputs -> WARN / ERROR.
    """

    def __init__(self, name: str, hardware_id: str = "", *, window: int = 1000,
                 warn_latency_ms: float | None = None, error_latency_ms: float | None = None,
                 stale_after_s: float | None = None, clock: Callable[[], float] = time.monotonic,
                 ratio_window_s: float = 30.0, ratio_min_inputs: int = 10, warn_ratio: float = 0.25,
                 error_ratio: float = 0.5) -> None:
        if not name:
            raise ValueError("name: a diagnostic status needs a non-empty name")
        if window < 1:
            raise ValueError(f"window: must be >= 1, got {window}")
        for field, v in (("warn_latency_ms", warn_latency_ms), ("error_latency_ms", error_latency_ms),
                         ("stale_after_s", stale_after_s)):
            if v is not None and not v > 0:
                raise ValueError(f"{field}: must be > 0 or None, got {v}")
        if not ratio_window_s > 0 or ratio_min_inputs < 1 or not 0 < warn_ratio <= error_ratio <= 1:
            raise ValueError("ratio_window_s > 0, ratio_min_inputs >= 1 and 0 < warn_ratio <= error_ratio <= 1 "
                             f"required, got {ratio_window_s}, {ratio_min_inputs}, {warn_ratio}, {error_ratio}")
        self.ratio_window_s, self.ratio_min_inputs = float(ratio_window_s), int(ratio_min_inputs)
        self.warn_ratio, self.error_ratio = float(warn_ratio), float(error_ratio)
        #: per-second buckets [second, received, rejected + dropped] of the sliding window
        self._buckets: deque[list[float]] = deque()
        self.name = name
        self.hardware_id = hardware_id
        self.warn_latency_ms = warn_latency_ms
        self.error_latency_ms = error_latency_ms
        self.stale_after_s = stale_after_s
        self._clock = clock
        self._lock = threading.Lock()
        self._counts = dict.fromkeys(_COUNTERS, 0)
        self._reported = dict.fromkeys(_COUNTERS, 0)
        self._latency: deque[float] = deque(maxlen=int(window))
        self._start = clock()
        self._last_received: float | None = None
        self.last_rejection = ""
        self.last_drop = ""
        self._error = ""
        self._warning = ""
        self._values: dict[str, str] = {}

    # ------------------------------------------------------------------ counting
    def _bucket(self, now: float, received: int, failed: int) -> None:
        """Add to the sliding window (lock held)."""
        sec = float(int(now))
        if self._buckets and self._buckets[-1][0] == sec:
            self._buckets[-1][1] += received
            self._buckets[-1][2] += failed
        else:
            self._buckets.append([sec, float(received), float(failed)])
        while self._buckets and self._buckets[0][0] < now - self.ratio_window_s:
            self._buckets.popleft()

    def window_counts(self) -> tuple[int, int]:
        """``(received, rejected + dropped)`` in the sliding window (the last ``ratio_window_s`` s)."""
        now = self._clock()
        with self._lock:
            rx = sum(b[1] for b in self._buckets if b[0] >= now - self.ratio_window_s)
            bad = sum(b[2] for b in self._buckets if b[0] >= now - self.ratio_window_s)
        return int(rx), int(bad)

    def received(self, n: int = 1) -> None:
        """Count ``n`` inputs taken from a topic."""
        with self._lock:
            self._counts["received"] += int(n)
            self._last_received = self._clock()
            self._bucket(self._last_received, int(n), 0)

    def published(self, n: int = 1) -> None:
        """Count ``n`` outputs published."""
        with self._lock:
            self._counts["published"] += int(n)

    def rejected(self, reason: str | BaseException, n: int = 1) -> None:
        """Count ``n`` invalid inputs; ``reason`` should name the field (a ``MessageError`` does)."""
        with self._lock:
            self._counts["rejected"] += int(n)
            self.last_rejection = str(reason)
            self._bucket(self._clock(), 0, int(n))

    def dropped(self, n: int = 1, reason: str = "") -> None:
        """Count ``n`` valid inputs that were not processed (queue full, timeout, unmatched)."""
        with self._lock:
            self._counts["dropped"] += int(n)
            self._bucket(self._clock(), 0, int(n))
            if reason:
                self.last_drop = str(reason)

    def record_latency(self, seconds: float) -> None:
        """Add one latency sample (seconds; stored in a bounded window)."""
        s = float(seconds)
        if not np.isfinite(s) or s < 0:
            raise ValueError(f"seconds: latency must be finite and >= 0, got {seconds!r}")
        with self._lock:
            self._latency.append(s)

    @contextmanager
    def timed(self) -> Iterator[None]:
        """``with health.timed(): ...`` records the block's wall time as a latency sample."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.record_latency(time.perf_counter() - t0)

    def set_error(self, message: str) -> None:
        """Set a fatal condition (level ERROR until :meth:`clear_error`)."""
        with self._lock:
            self._error = str(message)

    def clear_error(self) -> None:
        with self._lock:
            self._error = ""

    def set_warning(self, message: str) -> None:
        """Set a persistent warning (level at least WARN until cleared with ``""``)."""
        with self._lock:
            self._warning = str(message)

    def set_value(self, key: str, value: Any) -> None:
        """Extra key/value reported with every status (e.g. a model id, a queue size)."""
        with self._lock:
            self._values[str(key)] = str(value)

    # ------------------------------------------------------------------ reading
    def value(self, key: str, default: str = "") -> str:
        """The extra value ``key`` as last set (``default`` when never set)."""
        with self._lock:
            return self._values.get(str(key), default)

    @property
    def counts(self) -> dict[str, int]:
        """Cumulative counters ``received``, ``published``, ``rejected``, ``dropped``."""
        with self._lock:
            return dict(self._counts)

    def latency_stats(self) -> tuple[float, float, int]:
        """``(median_ms, p99_ms, n_samples)`` over the window; NaNs when empty."""
        with self._lock:
            lat = np.fromiter(self._latency, dtype=np.float64)
        if lat.size == 0:
            return float("nan"), float("nan"), 0
        med, p99 = np.percentile(lat * 1e3, [50.0, 99.0])
        return float(med), float(p99), int(lat.size)

    def status(self, *, mark: bool = True) -> DiagnosticStatus:
        """Build the ``DiagnosticStatus`` by the module's rules.

        ``mark`` ends the current report period (the next status judges only later changes);
        pass ``False`` to peek.
        """
        med, p99, n_lat = self.latency_stats()
        win_rx, win_bad = self.window_counts()
        now = self._clock()
        with self._lock:
            counts = dict(self._counts)
            delta = {k: counts[k] - self._reported[k] for k in _COUNTERS}
            if mark:
                self._reported = dict(counts)
            error, warning = self._error, self._warning
            last_rej, last_drop = self.last_rejection, self.last_drop
            last_rx = self._last_received
            extra = dict(self._values)
        errors: list[str] = []
        warns: list[str] = []
        if error:
            errors.append(error)
        if delta["received"] > 0 and delta["rejected"] >= delta["received"]:
            errors.append(f"all {delta['received']} inputs of the period rejected: {last_rej}")
        elif delta["rejected"]:
            warns.append(f"{delta['rejected']} rejected: {last_rej}")
        if delta["dropped"]:
            warns.append(f"{delta['dropped']} dropped" + (f": {last_drop}" if last_drop else ""))
        if win_rx >= self.ratio_min_inputs:
            share = min(win_bad, win_rx) / win_rx
            why = last_rej if last_rej else last_drop
            text = (f"{win_bad} of {win_rx} inputs rejected or dropped in the last {self.ratio_window_s:g} s"
                    + (f" (last: {why})" if why else ""))
            if share >= self.error_ratio:
                errors.append(text)
            elif share >= self.warn_ratio:
                warns.append(text)
        if n_lat and self.error_latency_ms is not None and p99 > self.error_latency_ms:
            errors.append(f"p99 latency {p99:.1f} ms > {self.error_latency_ms:g} ms")
        elif n_lat and self.warn_latency_ms is not None and med > self.warn_latency_ms:
            warns.append(f"median latency {med:.1f} ms > {self.warn_latency_ms:g} ms")
        if self.stale_after_s is not None:
            since = now - (last_rx if last_rx is not None else self._start)
            if since > self.stale_after_s:
                warns.append(f"no input for {since:.1f} s")
        if warning:
            warns.append(warning)
        if errors:
            level, message = ERROR, "; ".join(errors + warns)
        elif warns:
            level, message = WARN, "; ".join(warns)
        else:
            level, message = OK, "OK"
        values = {k: str(v) for k, v in counts.items()}
        values.update({
            "latency_median_ms": "nan" if not n_lat else f"{med:.3f}",
            "latency_p99_ms": "nan" if not n_lat else f"{p99:.3f}",
            "latency_samples": str(n_lat),
            "last_rejection": last_rej,
            "last_drop": last_drop,
            "window_received": str(win_rx),
            "window_rejected_or_dropped": str(win_bad),
        })
        values.update(extra)
        return DiagnosticStatus(level=level, name=self.name, message=message, hardware_id=self.hardware_id,
                                values=[KeyValue(key=k, value=v) for k, v in values.items()])

    def diagnostic_array(self, stamp: Any = None, *, mark: bool = True) -> DiagnosticArray:
        """A ``DiagnosticArray`` holding :meth:`status` (``stamp``: ``builtin_interfaces/Time``)."""
        arr = DiagnosticArray(status=[self.status(mark=mark)])
        if stamp is not None:
            arr.header.stamp = stamp
        return arr


def attach_diagnostics(node: Any, health: NodeHealth, period_s: float = 1.0,
                       topic: str = "/diagnostics") -> tuple[Any, Any]:
    """Publish ``health`` on ``topic`` every ``period_s`` seconds from a timer of ``node``.

    Returns ``(publisher, timer)``. The array's stamp is the node clock's time. QoS: reliable,
    depth 10, volatile (:func:`geocond_ros.qos.diagnostics_qos`).
    """
    from geocond_ros.qos import diagnostics_qos

    if not period_s > 0:
        raise ValueError(f"period_s: must be > 0, got {period_s}")
    pub = node.create_publisher(DiagnosticArray, topic, diagnostics_qos())

    def _tick() -> None:
        pub.publish(health.diagnostic_array(node.get_clock().now().to_msg()))

    timer = node.create_timer(float(period_s), _tick)
    return pub, timer
