"""Node parameters declared once: name, default (its type is the parameter's), description, valid
values and the command-line flag, from which everything else derives.

A node lists its parameters as one :class:`Parameters` of :class:`Param`; from it come

* the rclpy declarations (:meth:`Parameters.declare`: described, coerced to the default's type,
  range-checked, :func:`geocond_ros.nodes.declare`),
* the start-up validation (each :class:`~geocond_ros.nodes.Limit`, also added to the description
  that ``ros2 param describe`` shows),
* the argparse flags of the node's entry point and of ``geocond play`` / ``record``
  (:meth:`Parameters.add_arguments`; a flag left unset is no override, so the precedence stays
  flag > ``--ros-args`` / params file > default) and the flag -> parameter map
  (:attr:`Parameters.cli`) that :func:`geocond_ros.nodes.run_node` turns into overrides,
* the ``PARAMETERS`` (``name -> (default, description)``) and ``LIMITS`` (``name -> Limit``)
  tables each node module still exports (tests, the supervisor's config check).

ROS-free at import (rclpy is imported only by :meth:`Parameters.declare`).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any, Iterable, Iterator, Mapping

from geocond_ros.nodes import Limit, add_ros_args, coerce_parameter, declare

__all__ = ["Param", "Parameters", "DIAGNOSTICS_PERIOD", "MANAGED", "AUTOSTART", "QOS_DEPTH"]


@dataclass(frozen=True)
class Param:
    """One node parameter.

    ``default``: its value and type (``[]``: a string array; ``float('inf')`` a float);
    ``limit``: valid values (numbers: a range, strings: ``choices``), checked at start-up;
    ``flag``: the command-line flag(s), ``True`` = ``--name-with-dashes``, ``False`` = none;
    ``metavar`` / ``action`` (``"append"``: one value per flag, else lists take ``nargs="+"``)
    refine the flag."""

    name: str
    default: Any
    description: str
    limit: Limit | None = None
    flag: bool | tuple[str, ...] = False
    metavar: str | None = None
    action: str | None = None

    def __post_init__(self) -> None:
        if self.limit is not None:
            self.limit.check(self.name, self.default)  # a default outside its own range is a bug

    @property
    def flags(self) -> tuple[str, ...]:
        if self.flag is True:
            return ("--" + self.name.replace("_", "-"),)
        return tuple(self.flag) if self.flag else ()

    @property
    def described(self) -> str:
        """The description with the valid values appended (what rclpy is given)."""
        if self.limit is None:
            return self.description
        return f"{self.description} Valid: {self.limit.describe()}."

    def argparse_kwargs(self) -> dict[str, Any]:
        """``add_argument`` keywords of the flag: typed like the default, ``None`` = not given."""
        d = self.default
        shown = ("true" if d else "false") if isinstance(d, bool) else repr(d) if d in ("", []) else f"{d}"
        kw: dict[str, Any] = {"dest": self.name, "default": None, "help": f"{self.description} Default: {shown}."}
        if isinstance(d, bool):
            kw.update(action="store_const", const=True)
        elif isinstance(d, list):
            kw.update(action=self.action or "extend")
            if kw["action"] == "extend":
                kw["nargs"] = "+"
        elif isinstance(d, (int, float)):
            kw["type"] = type(d)
        if self.limit is not None and self.limit.choices is not None:
            kw["choices"] = self.limit.choices
        if self.metavar is not None:
            kw["metavar"] = self.metavar
        return kw


class Parameters:
    """The parameters of one node, in declaration order (names unique)."""

    def __init__(self, params: Iterable[Param]) -> None:
        self._params: dict[str, Param] = {}
        for p in params:
            if p.name in self._params:
                raise ValueError(f"parameter {p.name!r} declared twice")
            self._params[p.name] = p

    def __iter__(self) -> Iterator[Param]:
        return iter(self._params.values())

    def __getitem__(self, name: str) -> Param:
        return self._params[name]

    def __contains__(self, name: object) -> bool:
        return name in self._params

    @property
    def table(self) -> dict[str, tuple[Any, str]]:
        """``name -> (default, description)``."""
        return {p.name: (p.default, p.description) for p in self}

    @property
    def limits(self) -> dict[str, Limit]:
        """``name -> Limit`` of the parameters that have one."""
        return {p.name: p.limit for p in self if p.limit is not None}

    @property
    def cli(self) -> dict[str, str]:
        """argparse dest -> parameter of the parameters that have a flag (or are positional)."""
        return {p.name: p.name for p in self if p.flags}

    def declare(self, node: Any) -> dict[str, Any]:
        """Declare every parameter on ``node``; returns ``name -> value``. Raises
        :class:`geocond_ros.nodes.ParameterError` (``name: must be ..., got ...``) for the first
        value that cannot be coerced to its type or is out of range, before the node does anything else."""
        return {p.name: declare(node, p.name, p.default, p.described, limit=p.limit) for p in self}

    def read(self, node: Any) -> dict[str, Any]:
        """The current values of the parameters :meth:`declare` declared on ``node`` (set since, e.g. by
        ``ros2 param set``), coerced and range-checked as at declaration (:class:`ParameterError`)."""
        from rclpy.exceptions import ParameterUninitializedException

        out = {}
        for p in self:
            try:
                value = node.get_parameter(p.name).value
            except ParameterUninitializedException:  # a string array declared without a value
                value = []
            value = list(value) if isinstance(value, (list, tuple)) else ([] if value is None else value)
            value = coerce_parameter(p.name, value, p.default, p.limit)
            if p.limit is not None:
                p.limit.check(p.name, value)
            out[p.name] = value
        return out

    def add_arguments(self, parser: argparse.ArgumentParser, *, positional: Mapping[str, str] | None = None,
                      ros_args: bool = True) -> None:
        """Add the flag of every parameter that has one; ``positional`` (name -> metavar) makes those
        parameters positional arguments instead (``geocond play BAG``); then ``--ros-args``."""
        positional = dict(positional or {})
        for p in self:
            if p.name in positional:
                kw = p.argparse_kwargs()
                parser.add_argument(p.name, metavar=positional[p.name], help=kw["help"])
            elif p.flags:
                parser.add_argument(*p.flags, **p.argparse_kwargs())
        if ros_args:
            add_ros_args(parser)


#: Parameters most nodes share.
DIAGNOSTICS_PERIOD = Param("diagnostics_period", 1.0, "Seconds between /diagnostics reports.",
                           Limit(0, 3600, lo_open=True))


#: Start as a lifecycle (managed) node (predictor, frontend, pose_graph; issue 18): read before the
#: node is built (:func:`geocond_ros.nodes.run_node`), from the flag or ``-p`` / the params file.
MANAGED = Param("managed", False, "Start as a lifecycle (managed) node: unconfigured until configured through "
                                  "/<node>/change_state (configure loads and validates the model, activate "
                                  "subscribes, deactivate drains, cleanup frees the model). Default: a plain node "
                                  "that configures itself and runs at once.", flag=True)


#: A managed node that drives itself to active at start (what ``ros2 launch ... managed:=true`` sets).
AUTOSTART = Param("autostart", False, "Managed only: configure and activate at start, as a lifecycle manager with "
                                      "autostart would (the lifecycle services stay for later transitions; a failed "
                                      "configure leaves the node unconfigured, the reason on /diagnostics). Ignored "
                                      "by a plain node.", flag=True)


def QOS_DEPTH(default: int, description: str, flag: bool | tuple[str, ...] = False) -> Param:  # noqa: N802
    """The ``qos_depth`` parameter (KEEP_LAST depth, 1..100000) with a node's own default and wording."""
    return Param("qos_depth", default, description, Limit(1, 100_000), flag=flag)
