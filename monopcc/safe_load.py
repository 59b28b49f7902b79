"""Reading the torch files users hand us (checkpoints, model files, weights): `weights_only=True`, so that
no code stored in a file ever runs, and every failure is an error that names the file and the problem."""
import pickle
import re
from pathlib import Path

import torch

# torch names the refused global one way or the other, depending on whether its whole module is blocked
_REFUSED_GLOBAL = re.compile(r"(?:Unsupported global: GLOBAL|unsupported GLOBAL) (\S+)")
# how torch.save's files begin: a zip archive, or (the legacy format) a pickle of protocol 2 or later
_TORCH_FILE_STARTS = (b"PK\x03\x04", b"\x80")
_TEXT_BYTES = frozenset(range(0x20, 0x7F)) | frozenset(b"\t\n\r\f") | frozenset(range(0x80, 0x100))


def _not_written_by_torch(path: Path) -> str | None:
    """What `path` holds when it plainly is no file of torch.save's ("empty", "text", …), or None."""
    with path.open("rb") as f:
        head = f.read(4096)
    if head.startswith(_TORCH_FILE_STARTS):
        return None
    if not head:
        return "it is empty"
    if set(head) <= _TEXT_BYTES:
        return "it is text, not a file written by torch.save"
    return "it is neither a zip archive nor a pickle, so not a file written by torch.save"


def load_weights_only(path, error: type[Exception], kind: str):
    """The object stored in `path` (tensors and plain types only), or `error` naming the file.

    `kind` says what the file should be ("checkpoint", "model file", …) in the messages.
    """
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: {kind} not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, not a torch file, or carrying code that weights_only refuses
        needed = _REFUSED_GLOBAL.search(str(e)) if isinstance(e, pickle.UnpicklingError) else None
        if needed:
            raise error(f"{path}: not a readable {kind}: refused, it needs arbitrary unpickling "
                        f"({needed.group(1)}); only tensors and plain types are loaded") from e
        if (holds := _not_written_by_torch(path)) is not None:
            raise error(f"{path}: not a readable {kind}: {holds}") from e
        raise error(f"{path}: not a readable {kind} ({type(e).__name__}: {e})") from e
