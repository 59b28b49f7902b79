"""README.md's command lines as a user copies them: the lines of its bash blocks."""
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_blocks() -> list[list[str]]:
    """The command lines of each bash block in README.md, stripped, a line ending in a backslash joined with
    the next as the shell joins them."""
    return [[line.strip() for line in block.replace("\\\n", " ").splitlines() if line.strip()]
            for block in re.findall(r"```bash\n(.*?)```", README.read_text(), re.S)]


def readme_commands(prefix: str) -> list[str]:
    """Every command line in README.md's bash blocks that starts with `prefix`; at least one."""
    found = [line for block in readme_blocks() for line in block if line.startswith(prefix)]
    assert found, f"README.md has no command line starting with {prefix!r}"
    return found


def readme_command(prefix: str) -> str:
    """The first command line in README.md's bash blocks that starts with `prefix`."""
    return readme_commands(prefix)[0]
