"""The import graph, read from the source with `ast`: every arrow goes down the layers that
docs/ARCHITECTURE.md draws, no modules of a room import one another round a circle, the library never imports
ROS or a command-line module, and the ROS layer and the tools never import a command-line module as a library."""
import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# monopcc's rooms, lowest first; a module may import its own room and any room of a lower rank
RANKS = {"geometry": 0, "messages": 0, "safe_load": 0, "data": 1, "networks": 1, "method": 2, "inference": 2,
         "evaluation": 3, "training": 4}
ENTRY_FOLDERS = ("training", "benchmarks")  # top-level folders of command-line tools


def imports(path: Path, root: Path = REPO) -> set[str]:
    """The absolute names of the modules `path` (under `root`) imports, relative imports resolved."""
    package = ".".join(path.relative_to(root).with_suffix("").parts[:-1])
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
    return names


def room(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "monopcc" and len(parts) > 1 and parts[1] in RANKS else None


def _sources(folder: str):
    return sorted((REPO / folder).rglob("*.py"))


def command_line_modules() -> set[str]:
    """Dotted names of the tools in training/ and benchmarks/: the modules with a `main` or a
    `__main__` guard (helper modules beside them, without either, are libraries)."""
    names = set()
    for folder in ENTRY_FOLDERS:
        for path in _sources(folder):
            text = path.read_text()
            if "def main(" in text or 'if __name__ == "__main__"' in text:
                names.add(".".join(path.relative_to(REPO).with_suffix("").parts))
    return names


def layer_violations(path: Path, root: Path = REPO) -> list[str]:
    """What is wrong with the imports of library module `path`: ROS or a tool imported, or an upward arrow."""
    own = room(".".join(path.relative_to(root).with_suffix("").parts))
    problems = []
    for name in sorted(imports(path, root)):
        target = room(name)
        if name.split(".")[0] in ("rclpy", "monopcc_ros", *ENTRY_FOLDERS):
            problems.append(f"imports {name}")
        elif own is not None and target is not None and target != own and RANKS[target] >= RANKS[own]:
            problems.append(f"({own}) imports {name} ({target}): not a downward arrow")
    return problems


def module_graph(root: Path = REPO) -> dict[str, set[str]]:
    """monopcc's modules, each with the other monopcc modules it imports (at the top or inside a function)."""
    paths = {".".join(p.relative_to(root).with_suffix("").parts).removesuffix(".__init__"): p
             for p in sorted((root / "monopcc").rglob("*.py"))}
    return {name: {n for n in imports(path, root) if n in paths and n != name} for name, path in paths.items()}


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The groups of modules that reach one another through their imports: each a circle, sorted."""
    reach = {}
    for start in graph:
        seen, todo = set(), [start]
        while todo:
            found = graph[todo.pop()] - seen
            seen |= found
            todo += found
        reach[start] = seen
    return sorted({tuple(sorted(m for m in graph if m in reach[name] and name in reach[m]))
                   for name in graph if name in reach[name]})


@pytest.mark.parametrize("path", _sources("monopcc"), ids=lambda p: str(p.relative_to(REPO)))
def test_the_library_imports_only_down_and_never_ros(path):
    assert layer_violations(path) == []


@pytest.mark.parametrize("folder", ["monopcc", "monopcc_ros", "training", "benchmarks"])
def test_no_command_line_module_is_imported_as_a_library(folder):
    tools = command_line_modules()
    assert {"training.train", "training.evaluate", "benchmarks.pcc_ablation"} <= tools
    for path in _sources(folder):
        siblings = {p.stem for p in path.parent.glob("*.py")}  # a tool's folder put on sys.path makes them importable
        for name in imports(path):
            if name.split(".")[0] in siblings and path.parent.name in ENTRY_FOLDERS:
                name = f"{path.parent.name}.{name}"
            assert name not in tools, f"{path.relative_to(REPO)} imports the command-line module {name}"


def test_the_layering_check_finds_upward_and_sideways_arrows_and_ros(tmp_path):
    module = tmp_path / "monopcc" / "method" / "bad.py"
    module.parent.mkdir(parents=True)
    module.write_text("import rclpy\nfrom monopcc.training.trainer import train\nfrom ..inference import engine\n"
                      "from .losses import ssim\nfrom monopcc.geometry import project\n")
    assert layer_violations(module, tmp_path) == [
        "(method) imports monopcc.inference (inference): not a downward arrow",
        "(method) imports monopcc.inference.engine (inference): not a downward arrow",
        "(method) imports monopcc.training.trainer (training): not a downward arrow",
        "(method) imports monopcc.training.trainer.train (training): not a downward arrow",
        "imports rclpy"]


def test_no_modules_of_the_library_import_one_another_round_a_circle():
    assert circles(module_graph()) == []


def test_the_circle_check_finds_a_circle_through_a_lazy_import(tmp_path):
    room = tmp_path / "monopcc" / "inference"
    room.mkdir(parents=True)
    (room / "engine.py").write_text("from monopcc.inference.backends import STRATEGIES\n")
    (room / "backends.py").write_text("from monopcc.inference.onnx import onnx_runner\n")
    (room / "onnx.py").write_text("def frames():\n    from monopcc.inference.engine import warmup_frames\n")
    (room / "heads.py").write_text("from torch import nn\n")
    assert circles(module_graph(tmp_path)) == [
        ("monopcc.inference.backends", "monopcc.inference.engine", "monopcc.inference.onnx")]
