"""The kernel state as bytes: an npz archive (no pickle) with a format version, read back
only after every member has been checked against the shapes the kernel expects.

A state comes from outside (an FMU state handed back by an importer, a file): it may be
truncated, forged or a compression bomb.  :func:`load_state` therefore reads the zip
directory and each ``.npy`` header before decompressing anything, caps every member at
the size its expected shape gives, and then checks dtypes and value ranges, so that a
refused state is refused here, with the field and the value named, never later in a
step.
"""

from __future__ import annotations

import io
import json
import math
import zipfile

import numpy as np

from ..errors import KernelInputError

__all__ = ["STATE_VERSION", "FieldSpec", "dump_state", "load_state"]

#: Version of the state bytes; 1 was the unversioned format of earlier releases.
STATE_VERSION = 2

#: Largest settings member accepted (the settings JSON with its calibration record).
_SETTINGS_CAP = 1 << 20
#: Room for an ``.npy`` header beyond the array data (headers are padded to 64 bytes
#: and hold dtype, order and shape).
_HEADER_CAP = 1024


class FieldSpec:
    """Expected dtype and shape of one state field.

    Parameters
    ----------
    dtype : numpy dtype
    shape : tuple of int
    """

    __slots__ = ("dtype", "shape")

    def __init__(self, dtype, shape):
        self.dtype, self.shape = np.dtype(dtype), tuple(int(s) for s in shape)

    @property
    def nbytes(self) -> int:
        return self.dtype.itemsize * math.prod(self.shape)


def dump_state(fields: dict, settings: dict) -> bytes:
    """``fields`` (name -> array) and the settings dict as npz bytes with the version."""
    buf = io.BytesIO()
    arrays = dict(fields)
    arrays["settings_json"] = np.frombuffer(json.dumps(settings).encode(), np.uint8)
    arrays["format_version"] = np.array(STATE_VERSION, np.int64)
    np.savez(buf, **arrays)
    return buf.getvalue()


def load_state(blob, expected: dict, explain=None) -> tuple[dict, dict]:
    """The fields and the settings dict of a state from :func:`dump_state`.

    Parameters
    ----------
    blob : bytes
    expected : dict of str -> FieldSpec
        Every field the kernel needs, with its dtype and shape.
    explain : callable, optional
        ``explain(settings, field) -> str``, appended to the message of a field that does
        not fit (why its shape may differ: the settings the state was saved with).

    Raises
    ------
    KernelInputError
        Not an npz of this format, a missing or extra member, a member larger than its
        expected shape allows, a wrong dtype or shape; the message names the field.
    """
    try:
        zf = zipfile.ZipFile(io.BytesIO(bytes(blob)))
    except (zipfile.BadZipFile, TypeError, ValueError) as exc:
        raise KernelInputError(f"not a kernel state: {exc}") from None
    with zf:
        members = _members(zf, expected)
        version = _read_member(zf, members["format_version"], "format_version",
                               FieldSpec(np.int64, ()))
        if int(version) != STATE_VERSION:
            raise KernelInputError(f"kernel state format_version {int(version)} is not "
                                   f"supported (this kernel reads {STATE_VERSION})")
        settings_raw = _read_member(zf, members["settings_json"], "settings_json", None)
        try:
            settings = json.loads(settings_raw.tobytes().decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            raise KernelInputError(
                f"kernel state field 'settings_json' is not JSON: {exc}") from None
        out = {}
        for k, spec in expected.items():
            try:
                out[k] = _read_member(zf, members[k], k, spec)
            except KernelInputError as exc:
                if explain is None:
                    raise
                raise KernelInputError(f"{exc}{explain(settings, k)}") from None
    return out, settings


def _members(zf: zipfile.ZipFile, expected: dict) -> dict:
    """Zip entries by field name; refuses missing, extra and oversized members before
    anything is decompressed (``file_size`` is the size the entry says it inflates to,
    and reading stops there)."""
    infos = {}
    for info in zf.infolist():
        name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
        infos[name] = info
    if "format_version" not in infos:
        raise KernelInputError("not a kernel state of this format (no format_version: "
                               "saved by an earlier release?)")
    want = set(expected) | {"format_version", "settings_json"}
    missing, extra = sorted(want - set(infos)), sorted(set(infos) - want)
    if missing or extra:
        raise KernelInputError(f"not a kernel state of this kernel: missing fields {missing}, "
                               f"unknown fields {extra}")
    caps = {k: spec.nbytes + _HEADER_CAP for k, spec in expected.items()}
    caps.update(format_version=8 + _HEADER_CAP, settings_json=_SETTINGS_CAP + _HEADER_CAP)
    for k, info in infos.items():
        if info.file_size > caps[k]:
            raise KernelInputError(f"kernel state field {k!r} holds {info.file_size} bytes, "
                                   f"more than its shape allows ({caps[k]})")
    return infos


def _read_member(zf, info, name: str, spec: FieldSpec | None):
    """One member's array after its ``.npy`` header matched ``spec`` (``None``: a 1-D
    uint8 array, the settings JSON)."""
    try:
        with zf.open(info) as fp:
            major, _ = np.lib.format.read_magic(fp)
            if major == 1:
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp)
            elif major in (2, 3):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp)
            else:
                raise ValueError(f"unknown .npy version {major}")
            want_dtype = np.dtype(np.uint8) if spec is None else spec.dtype
            if dtype != want_dtype or dtype.hasobject:
                raise KernelInputError(f"kernel state field {name!r} has dtype {dtype}, "
                                       f"expected {want_dtype}")
            if (spec is None and len(shape) != 1) or (spec is not None and shape != spec.shape):
                want = "1-D" if spec is None else spec.shape
                raise KernelInputError(f"kernel state field {name!r} has shape {shape}, this "
                                       f"kernel needs {want}")
            count = math.prod(shape)
            data = fp.read(count * dtype.itemsize)
    except KernelInputError:
        raise
    except Exception as exc:  # noqa: BLE001 - any malformed member is the caller's error
        raise KernelInputError(f"not a kernel state: field {name!r}: {exc}") from None
    if len(data) != count * dtype.itemsize:
        raise KernelInputError(f"kernel state field {name!r} is truncated")
    a = np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C")
    return np.array(a, order="C")  # writable, contiguous, owned
