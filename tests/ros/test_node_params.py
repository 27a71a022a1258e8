"""geocond_ros.nodes.params / base: one declaration per parameter -> rclpy declaration, validation,
argparse flag; the shared node base class (real rclpy nodes)."""

from __future__ import annotations

import argparse
import importlib

import pytest

from geocond_ros.nodes import Limit, ParameterError
from geocond_ros.nodes.params import DIAGNOSTICS_PERIOD, Param, Parameters

NODES = ("batcher", "frontend", "predictor", "pose_graph", "bag_player", "recorder", "assessor")

SPEC = Parameters([
    Param("topic", "/in", "Input topic.", flag=True),
    Param("size", 5, "Frames per batch.", Limit(2, 10), flag=("--size", "-S")),
    Param("rate", 1.0, "Rate.", Limit(0.0, 5.0), flag=True),
    Param("mode", "a", "Mode.", Limit(choices=("a", "b")), flag=True),
    Param("loop", False, "Loop.", flag=True),
    Param("topics", [], "Topics.", flag=True, metavar="T"),
    Param("remap", [], "Remaps.", flag=True, action="append"),
    Param("hidden", 3, "No flag.", Limit(0, 9)),
    DIAGNOSTICS_PERIOD,
])


def _parser(**kw) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    SPEC.add_arguments(p, **kw)
    return p


def test_flags_derive_from_the_declaration():
    args = _parser().parse_args(["-S", "4", "--rate", "2.5", "--mode", "b", "--loop", "--topics", "/a", "/b",
                                 "--remap", "x:=y", "--remap", "z:=w", "--ros-args", "-p", "hidden:=1"])
    assert (args.size, args.rate, args.mode, args.loop, args.topics, args.remap) == (
        4, 2.5, "b", True, ["/a", "/b"], ["x:=y", "z:=w"])
    assert args.ros_args == ["-p", "hidden:=1"]
    unset = _parser().parse_args([])
    assert all(getattr(unset, n) is None for n in SPEC.cli)  # an unset flag is no override
    assert not hasattr(unset, "hidden") and "hidden" not in SPEC.cli
    with pytest.raises(SystemExit):
        _parser().parse_args(["--mode", "c"])  # choices come from the limit
    with pytest.raises(SystemExit):
        _parser().parse_args(["--size", "many"])  # the type from the default
    assert _parser(positional={"topic": "IN"}).parse_args(["/x"]).topic == "/x"
    assert "Default: 5." in _parser().format_help()


def test_tables_and_refused_declarations():
    assert SPEC.table["size"] == (5, "Frames per batch.")
    assert set(SPEC.limits) == {"size", "rate", "mode", "hidden", "diagnostics_period"}
    assert SPEC["size"].described == "Frames per batch. Valid: >= 2 and <= 10."
    with pytest.raises(ValueError, match="declared twice"):
        Parameters([Param("a", 1, "x"), Param("a", 2, "y")])
    with pytest.raises(ParameterError, match="^size: must be"):
        Param("size", 1, "Below its own range.", Limit(2, 10))


def test_every_node_exports_tables_derived_from_its_one_declaration():
    for node in NODES:
        mod = importlib.import_module(f"geocond_ros.nodes.{node}")
        assert mod.PARAMETERS == mod.SPEC.table and mod.LIMITS == mod.SPEC.limits
        p = argparse.ArgumentParser()
        mod.add_arguments(p)
        dests = {a.dest for a in p._actions} - {"help", "ros_args"}
        assert dests == set(mod.SPEC.cli), node


def test_base_class_declares_validates_and_plumbs(rclpy_context):
    from rclpy.parameter import Parameter

    from geocond_ros.nodes.base import node_base

    class Tiny(node_base()):
        NAME, PARAMETERS = "tiny", SPEC

        def configure(self) -> None:
            self.configured_with = dict(self.params)

    node = Tiny(rclpy_context, [Parameter("size", value=7), Parameter("rate", value=1)])
    try:
        assert node.configured_with["size"] == 7 and node.params["rate"] == 1.0  # an integer taken as a float
        assert node.describe_parameter("size").description == "Frames per batch. Valid: >= 2 and <= 10."
        assert node.health.name == node.get_fully_qualified_name() and not node.stop
        assert node in node.executor_.get_nodes()
    finally:
        node.executor_.shutdown()
        node.destroy_node()
    with pytest.raises(ParameterError, match="^size: must be an integer >= 2"):
        Tiny(rclpy_context, [Parameter("size", value=1)])

    class Nameless(node_base()):
        PARAMETERS = SPEC

    with pytest.raises(TypeError, match="needs NAME and PARAMETERS"):
        Nameless(rclpy_context)
