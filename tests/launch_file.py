"""launch/depth.launch.py as `ros2 launch` applies it, for tests.

launch and launch_ros have no wheels, so the file runs against stand-ins of the few classes it uses, which
only record what it asks for; `launch(**arguments)` then resolves every LaunchConfiguration to the given
argument or its declared default, as launch does, runs its OpaqueFunctions where they stand, and returns the
nodes it would start (a node whose condition is false is not started). ament_index_python is the real one: paths are the installed package's.
"""
from __future__ import annotations

import contextlib
import runpy
import sys
import types
from dataclasses import dataclass
from pathlib import Path

LAUNCH_FILE = Path(__file__).resolve().parents[1] / "launch" / "depth.launch.py"


class LaunchConfiguration:
    def __init__(self, variable_name: str):
        self.name = variable_name


class ParameterValue:
    def __init__(self, value, value_type=str):
        self.value, self.value_type = value, value_type


class IfCondition:
    def __init__(self, predicate):
        self.predicate = predicate


class DeclareLaunchArgument:
    def __init__(self, name: str, default_value: str | None = None, description: str = ""):
        self.name, self.default_value, self.description = name, default_value, description


class OpaqueFunction:
    def __init__(self, function):
        self.function = function


class LaunchContext:
    def __init__(self, launch_configurations: dict):
        self.launch_configurations = launch_configurations


class Node:
    def __init__(self, **kwargs):
        self.kwargs = kwargs


class LaunchDescription:
    def __init__(self, entities):
        self.entities = list(entities)


_STAND_INS = {
    "launch": {"LaunchDescription": LaunchDescription},
    "launch.actions": {"DeclareLaunchArgument": DeclareLaunchArgument, "OpaqueFunction": OpaqueFunction},
    "launch.conditions": {"IfCondition": IfCondition},
    "launch.substitutions": {"LaunchConfiguration": LaunchConfiguration},
    "launch_ros": {},
    "launch_ros.actions": {"Node": Node},
    "launch_ros.parameter_descriptions": {"ParameterValue": ParameterValue},
}


@contextlib.contextmanager
def _stand_in_modules():
    saved = {name: sys.modules.get(name) for name in _STAND_INS}
    for name, members in _STAND_INS.items():
        module = types.ModuleType(name)
        module.__dict__.update(members)
        sys.modules[name] = module
    try:
        yield
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module


def description() -> LaunchDescription:
    with _stand_in_modules():
        return runpy.run_path(str(LAUNCH_FILE))["generate_launch_description"]()


def declared_arguments() -> dict[str, DeclareLaunchArgument]:
    return {e.name: e for e in description().entities if isinstance(e, DeclareLaunchArgument)}


@dataclass
class LaunchedNode:
    """A node as launch_ros would start it, its substitutions resolved."""

    package: str
    executable: str
    name: str | None
    namespace: str
    parameters: list  # parameter file paths and {name: value} dicts, in order (later ones win)
    remappings: list[tuple[str, str]]
    arguments: list[str]

    def ros_args(self) -> list[str]:
        """The node's `--ros-args`: its name, namespace, remappings and parameter files, as launch_ros passes
        them; the dicts' parameters are left to `overrides()`."""
        args = ["--ros-args"]
        if self.name:
            args += ["-r", f"__node:={self.name}"]
        if self.namespace:
            args += ["-r", f"__ns:=/{self.namespace.lstrip('/')}"]
        for old, new in self.remappings:
            args += ["-r", f"{old}:={new}"]
        for entry in self.parameters:
            if not isinstance(entry, dict):
                args += ["--params-file", str(entry)]
        return args

    def overrides(self) -> dict:
        return {name: value for entry in self.parameters if isinstance(entry, dict) for name, value in entry.items()}


def _truth(text: str) -> bool:
    if text.lower() not in ("true", "false", "1", "0"):
        raise ValueError(f"a condition must be true, false, 1 or 0, got {text!r}")  # as launch refuses it
    return text.lower() in ("true", "1")


def launch(**arguments: str) -> list[LaunchedNode]:
    """The nodes `ros2 launch monopcc_ros depth.launch.py NAME:=VALUE …` starts with these arguments."""
    entities = description().entities
    values = {e.name: e.default_value for e in entities if isinstance(e, DeclareLaunchArgument)}
    values.update(arguments)

    def resolve(item):
        if isinstance(item, LaunchConfiguration):
            return values[item.name]
        if isinstance(item, ParameterValue):
            value = resolve(item.value)
            return _truth(value) if item.value_type is bool else item.value_type(value)
        if isinstance(item, (list, tuple)):
            return type(item)(resolve(i) for i in item)
        if isinstance(item, dict):
            return {k: resolve(v) for k, v in item.items()}
        return item

    nodes = []
    for entity in entities:  # in order, as launch visits them: an OpaqueFunction that raises ends the launch there
        if isinstance(entity, OpaqueFunction):
            entity.function(LaunchContext(values))
        if not isinstance(entity, Node):
            continue
        kwargs = {k: resolve(v) for k, v in entity.kwargs.items() if k != "condition"}
        condition = entity.kwargs.get("condition")
        if condition is not None and not _truth(resolve(condition.predicate)):
            continue
        nodes.append(LaunchedNode(kwargs["package"], kwargs["executable"], kwargs.get("name"),
                                  kwargs.get("namespace", ""), kwargs.get("parameters", []),
                                  list(kwargs.get("remappings", [])), list(kwargs.get("arguments", []))))
    return nodes
