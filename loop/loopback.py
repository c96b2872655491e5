"""The ``--loopback-scene`` of ``stvision control``: the plant's own floor motion as datagrams."""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from controller.plant import PlantOutputs
from controller.simulate import SensorModel
from loop.realtime_result import FLOORS, TABLE
from stvision.records import Feedback, State

__all__ = ["PlantScenePublisher"]


class PlantScenePublisher:
    """Publish the plant's own floor motion as feedback datagrams (the ``--loopback-scene``).

    A daemon thread wakes at ``fps``, takes the newest plant outputs handed over by the
    control loop (:meth:`observe`), adds :class:`SensorModel` white noise (the camera's
    measurement noise), waits ``delay_s`` (tracking and estimation time), and sends one
    datagram with targets ``table``, ``floor1``, ``floor2`` to ``url`` (capture time = when
    the sample was taken). Closing sends the end-of-stream datagrams.

    Parameters
    ----------
    url : str
        Destination ``udp://HOST:PORT`` (the controller's listening address).
    fps : float
        Camera frame rate.
    sensor : SensorModel
        Noise levels (``noise_d_mm``, ``noise_v_mm_s``, ``noise_a_mm_s2``) and seed.
    delay_s : float
        Processing delay between the sample and the datagram.
    key : bytes or None
        Shared key: sign the datagrams (HMAC-SHA256), as ``stvision live --key-file``.
    """

    def __init__(
        self,
        url: str,
        *,
        fps: float = 240.0,
        sensor: SensorModel | None = None,
        delay_s: float = 0.002,
        key: bytes | None = None,
    ) -> None:
        from stvision.sinks.udp import UdpSink

        if fps <= 0:
            raise ValueError("fps must be positive")
        self.fps = float(fps)
        self.sensor = sensor or SensorModel.vision()
        self.delay_s = max(0.0, float(delay_s))
        self._udp = UdpSink(url, (TABLE, *FLOORS), key=key)
        self._latest: tuple[int, PlantOutputs] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="loopback-scene", daemon=True)
        self.frames = 0

    def observe(self, t_ns: int, truth: PlantOutputs) -> None:
        """Hand over the plant's outputs at monotonic time ``t_ns`` (called by the loop)."""
        self._latest = (t_ns, truth)

    def start(self) -> PlantScenePublisher:
        self._thread.start()
        return self

    def _run(self) -> None:
        s = self.sensor
        rng = np.random.default_rng(s.seed + 1)
        sig = np.array([s.noise_d_mm, s.noise_v_mm_s, s.noise_a_mm_s2] * 3)
        period = 1.0 / self.fps
        t_next = time.monotonic()
        seq = 0
        while not self._stop.is_set():
            t_next += period
            wait = t_next - time.monotonic()
            if wait > 0:
                if self._stop.wait(wait):
                    break
            else:
                t_next = time.monotonic()  # late: no burst of catch-up frames
            snap = self._latest
            if snap is None:
                continue
            t_ns, y = snap
            v = np.array(y.kinematics()) + rng.standard_normal(9) * sig
            if self.delay_s and self._stop.wait(self.delay_s):
                break
            t_s = t_ns * 1e-9
            states = {
                name: State(seq, t_s, name, v[3 * i], 0.0, v[3 * i + 1], 0.0, v[3 * i + 2], 0.0)
                for i, name in enumerate((TABLE, *FLOORS))
                if math.isfinite(v[3 * i])
            }
            self._udp.write(Feedback(seq, seq, t_s, states, t_ns))
            seq += 1
            self.frames = seq

    def close(self) -> None:
        """Stop the thread and send the end-of-stream datagrams; idempotent."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        self._udp.close()

    def __enter__(self) -> PlantScenePublisher:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
