"""Shared fixtures: reference data, a per-test ROS domain, the sample bag."""
import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

from monopcc.inference.threads import wait_passively

wait_passively()  # as depth_node does, before torch loads: the suite's runtimes share two cores

import torch  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
REFERENCE = Path(__file__).resolve().parent / "reference" / "official_monopcc"
EFFICIENTNET_REFERENCE = REFERENCE.parent / "efficientnet_lite0"

torch.set_num_threads(2)

# The engine keeps ONNX exports, compiled models and `auto`'s races in the user's cache folder: the tests,
# and the nodes they start, keep theirs in one folder of this session instead.
os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="monopcc-test-cache-")
atexit.register(shutil.rmtree, os.environ["XDG_CACHE_HOME"], True)

# `ros2 run` finds packages through the ament index; a pip install puts this package's index entry under
# the interpreter's prefix, so that prefix must be searched (as `make test` arranges, and as here when
# pytest is started directly).
_prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
if sys.prefix not in _prefixes:
    os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([sys.prefix, *_prefixes])
# and the executables there start with `#!/usr/bin/env python3`, which must be this interpreter
_bin = str(Path(sys.executable).parent)
if _bin not in os.environ.get("PATH", "").split(os.pathsep):
    os.environ["PATH"] = os.pathsep.join([_bin, os.environ.get("PATH", "")])


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    """The official MonoPCC reference data (tests/reference/official_monopcc, see its README)."""
    if not REFERENCE.is_dir():
        pytest.fail(f"reference data not found at {REFERENCE}")
    return REFERENCE


# Each pytest process (pytest-xdist's workers: gw0, gw1, …) takes domains from a range of its own.
_WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:] or 0)
_DOMAINS = range(40 + 50 * (_WORKER % 3), 90 + 50 * (_WORKER % 3))
_next_domain = [os.getpid() % len(_DOMAINS)]


@pytest.fixture
def ros_domain(monkeypatch):
    """A ROS domain of its own, on localhost only, so that graph tests never hear each other."""
    _next_domain[0] = (_next_domain[0] + 1) % len(_DOMAINS)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(_DOMAINS[_next_domain[0]]))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return _DOMAINS[_next_domain[0]]


@pytest.fixture
def graph(ros_domain):
    """A context and a multi-threaded executor spinning in the background, on this test's ROS domain; nodes
    are added with `add` (see ros_graph.spinning_graph)."""
    from rclpy.executors import MultiThreadedExecutor
    from ros_graph import spinning_graph
    with spinning_graph(lambda context: MultiThreadedExecutor(num_threads=3, context=context)) as graph:
        yield graph


@pytest.fixture(scope="session")
def tf2_msgs(tmp_path_factory):
    """tf2_msgs (TFMessage), which a ROS 2 install has and no wheel ships, built from its message definition
    (tests/tf2_msgs_package) by the rosidl generators in a colcon workspace, and taken into this process as
    `source install/setup.bash` gives it to a new one: its Python package on sys.path, its libraries loaded
    (what LD_LIBRARY_PATH does at a process's start). The TFMessage class."""
    import ctypes
    from colcon import colcon_build
    install = colcon_build(tmp_path_factory.mktemp("tf2_ws"), {"tf2_msgs": REPO / "tests" / "tf2_msgs_package"},
                           "-DCMAKE_INSTALL_RPATH_USE_LINK_PATH=ON")  # the wheels' libraries, from its own
    prefix = install / "tf2_msgs"
    libraries = sorted((prefix / "lib").glob("lib*.so"))
    while libraries:  # in an order in which each one's own libraries are loaded before it
        loaded = []
        for library in libraries:
            try:
                ctypes.CDLL(str(library), mode=ctypes.RTLD_GLOBAL)
                loaded.append(library)
            except OSError:
                pass
        assert loaded, f"none of {libraries} loads"
        libraries = [library for library in libraries if library not in loaded]
    sys.path.insert(0, str(next((prefix / "lib").glob("python3*/site-packages"))))
    from tf2_msgs.msg import TFMessage
    return TFMessage
