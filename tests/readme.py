"""What a user copies from README.md and the guides in docs/ (README first, then the guides by name): the
command lines of their bash blocks, and their prose."""
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def guides() -> list[Path]:
    """README.md, then every guide in docs/ by name."""
    return [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def guides_text() -> str:
    """README.md and the guides in docs/ as one text, each run of whitespace one space, so that a sentence is
    found whichever file holds it and however its lines break."""
    return " ".join(" ".join(path.read_text().split()) for path in guides())


def readme_blocks() -> list[list[str]]:
    """The command lines of each bash block in README.md and the guides, stripped, a line ending in a backslash
    joined with the next as the shell joins them."""
    return [[line.strip() for line in block.replace("\\\n", " ").splitlines() if line.strip()]
            for path in guides() for block in re.findall(r"```bash\n(.*?)```", path.read_text(), re.S)]


def readme_commands(prefix: str) -> list[str]:
    """Every command line in the bash blocks of README.md and the guides that starts with `prefix`; at least one."""
    found = [line for block in readme_blocks() for line in block if line.startswith(prefix)]
    assert found, f"neither README.md nor docs/*.md has a command line starting with {prefix!r}"
    return found


def readme_command(prefix: str) -> str:
    """The first command line starting with `prefix` in README.md, else in the guides."""
    return readme_commands(prefix)[0]
