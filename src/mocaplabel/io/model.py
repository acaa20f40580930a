"""Subject model files: :class:`~mocaplabel.core.model.SubjectModel` as versioned JSON.

The format is described in ``docs/model-format.md``. Writing is atomic (a temporary file in the
same folder, then a rename), so a crash never leaves a half-written model behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

from mocaplabel.core.model import SubjectModel
from mocaplabel.errors import FileFormatError, InputError, ModelError
from mocaplabel.io._common import FILE_MODE

#: Largest model file read (bytes); a 200-marker model is about 2 MB.
MAX_MODEL_BYTES = 64 * 1024 * 1024


def _compact(value: Any) -> str:
    return json.dumps(value, allow_nan=False, separators=(", ", ": "))


def _value(value: Any, indent: str) -> str:
    """A field's JSON: lists of lists one row per line, everything else on one line."""
    if isinstance(value, list) and value and all(isinstance(v, list) for v in value):
        inner = indent + "  "
        rows = ",\n".join(inner + _value(v, inner) for v in value)
        return "[\n" + rows + "\n" + indent + "]"
    return _compact(value)


def model_json(model: SubjectModel) -> str:
    """The JSON text of a model file: the fields in a fixed order, one per line, matrices one row
    per line (readable and diff-friendly), NaN written as ``null``."""
    fields = model.to_dict()
    body = ",\n".join(f"  {_compact(k)}: {_value(v, '  ')}" for k, v in fields.items())
    return "{\n" + body + "\n}\n"


def write_model(path: str | os.PathLike[str], model: SubjectModel) -> None:
    """Write ``model`` to ``path`` atomically, readable as any file made here (0666 less the
    umask, 0644 as a rule); raises :class:`FileFormatError` on I/O errors."""
    if not isinstance(model, SubjectModel):
        raise InputError(f"write_model needs a SubjectModel, got {type(model).__name__}")
    target = Path(path)
    text = model_json(model)
    fd = -1
    tmp = ""
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fd = -1
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, FILE_MODE)  # mkstemp makes it 0600: colleagues read models too
        os.replace(tmp, target)
        tmp = ""
    except OSError as exc:
        raise FileFormatError(path, f"cannot write model: {exc.strerror or exc}") from exc
    finally:
        if fd >= 0:
            os.close(fd)
        if tmp:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


def read_model(path: str | os.PathLike[str]) -> SubjectModel:
    """Read and validate a model file; raises :class:`FileFormatError` naming file and problem."""
    try:
        size = os.path.getsize(path)
        if size > MAX_MODEL_BYTES:
            raise FileFormatError(path, f"model file is {size} bytes, more than {MAX_MODEL_BYTES}")
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as exc:
        raise FileFormatError(path, f"cannot read model: {exc.strerror or exc}") from exc
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FileFormatError(path, "not a model file: not UTF-8 text") from exc
    try:
        data = json.loads(text, parse_constant=_reject_constant)
    except ValueError as exc:  # json.JSONDecodeError is a ValueError
        raise FileFormatError(path, f"not a model file: invalid JSON ({exc})") from exc
    except RecursionError as exc:
        raise FileFormatError(path, "not a model file: JSON nested too deeply") from exc
    try:
        return SubjectModel.from_dict(data)
    except ModelError as exc:
        raise FileFormatError(path, f"invalid subject model: {exc}") from exc


__all__ = ["MAX_MODEL_BYTES", "model_json", "read_model", "write_model"]
