"""Files: atomic writes (a file is either complete or absent) and the one JSON encoder."""
from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd


def current_umask() -> int:
    """The process umask (read by setting and restoring it)."""
    m = os.umask(0)
    os.umask(m)
    return m


@contextlib.contextmanager
def atomic_path(path, suffix: str | None = None):
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically
    (``os.replace``), on an exception it is removed, so ``path`` is never half-written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix if suffix is None else suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp" + suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp creates 0600: use the usual mode
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text_atomic(path, text: str) -> Path:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)
    return Path(path)


def jsonable(o):
    """``o`` with NumPy scalars and arrays, tuples and paths made JSON types; non-finite
    floats become None (JSON has no NaN)."""
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    if isinstance(o, (bool, np.bool_)):
        return bool(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, (np.floating, float)):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, Path):
        return str(o)
    return o


def write_json_atomic(path, obj) -> Path:
    """Write ``jsonable(obj)`` as indented JSON, atomically."""
    return write_text_atomic(path, json.dumps(jsonable(obj), indent=2) + "\n")


def write_csv_atomic(path, df: pd.DataFrame, **kw) -> Path:
    with atomic_path(path) as tmp:
        df.to_csv(tmp, index=False, **kw)
    return Path(path)


def write_image_atomic(path, image) -> Path:
    """Write an image (float in [0, 1] -> 8 bit, or integer arrays as is; RGB order)."""
    import cv2

    a = np.asarray(image)
    if a.dtype.kind == "f":
        a = np.clip(np.nan_to_num(a) * 255 + 0.5, 0, 255).astype(np.uint8)
    if a.ndim == 3 and a.shape[2] >= 3:
        a = a[..., [2, 1, 0] + list(range(3, a.shape[2]))]
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), a):
            raise OSError(f"could not write image {path}")
    return Path(path)
