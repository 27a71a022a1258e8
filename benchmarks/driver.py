"""The benchmarks' driver node: one rclpy context, an executor, the measured node's ``/diagnostics``."""

from __future__ import annotations

import time


class Driver:
    """A driver node on its own context that spins it; keeps the last ``/diagnostics`` values of ``node_name``
    (``self.diag``). Publishers and subscriptions go on ``self.node``."""

    def __init__(self, node_name: str, driver_name: str = "bench_driver") -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.ctx = Context()
        rclpy.init(args=[], context=self.ctx)  # not sys.argv: the benchmark's own flags are not ROS arguments
        self.node = rclpy.create_node(driver_name, context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.diag: dict[str, str] = {}

        def on_diag(msg) -> None:
            for st in msg.status:
                if st.name.endswith(node_name):
                    self.diag = {kv.key: kv.value for kv in st.values}

        from geocond_ros.qos import output_qos

        self.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, output_qos(50))

    def spin_for(self, seconds: float) -> None:
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            self.ex.spin_once(timeout_sec=0.005)

    def spin_until(self, cond, timeout: float) -> bool:
        end = time.perf_counter() + timeout
        while time.perf_counter() < end:
            if cond():
                return True
            self.ex.spin_once(timeout_sec=0.005)
        return cond()

    def paced(self, rate: float, seconds: float, send) -> int:
        """Call ``send(k)`` at ``rate`` Hz for ``seconds`` while spinning; returns the count."""
        n, t0 = int(rate * seconds), time.perf_counter()
        for k in range(n):
            while time.perf_counter() < t0 + k / rate:
                self.ex.spin_once(timeout_sec=0.0005)
            send(k)
        return n

    def close(self) -> None:
        self.ex.shutdown()
        self.node.destroy_node()
        self.ctx.try_shutdown()
