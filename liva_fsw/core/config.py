"""TOML configuration: loading and validation helpers, and writing.

Every data file of the project (vehicle, gains, scenarios, thruster calibration, daemon config)
is TOML, parsed with :mod:`tomllib` and validated into frozen dataclasses.  A bad file never
gives a traceback from deep inside the code: it gives a :class:`ConfigError` that names the
file, the key, the bad value and what is allowed.  Files the tools write (gains, calibrations,
maps) are serialised by a TOML writer (:func:`toml_text`, tomli-w), never by hand.
"""
from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import tomli_w


class ConfigError(ValueError):
    """A configuration value is missing or invalid.

    ``str(err)`` reads ``FILE: KEY = VALUE: what is allowed``.
    """

    def __init__(self, file: str | Path | None, key: str, value: Any, allowed: str):
        self.file = str(file) if file is not None else "<config>"
        self.key = key
        self.value = value
        self.allowed = allowed
        shown = "<missing>" if value is _MISSING else repr(summarise(value))
        super().__init__(f"{self.file}: {key} = {shown}: {allowed}")


class _Missing:
    def __repr__(self) -> str:
        return "<missing>"


_MISSING = _Missing()


def toml_text(doc: Mapping, header: str = "") -> str:
    """``doc`` as TOML text, written by tomli-w (every string quoted and escaped, so any value
    reads back as it was), after ``header`` as ``#`` comment lines (a TOML writer writes no
    comments).  numpy numbers and arrays become plain numbers and arrays."""
    return toml_comments(header) + tomli_w.dumps(_plain(doc))


def toml_comments(text: str) -> str:
    """``text`` as TOML comment lines (``# line``; ``#`` for an empty line)."""
    return "".join(("# " + ln if ln else "#") + "\n" for ln in text.splitlines())


def _plain(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in v]
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return v


def data_path(*parts: str) -> Path:
    """Path of a file shipped in ``liva_fsw/data`` (vehicle, gains, scenarios, thrusters)."""
    return Path(str(resources.files("liva_fsw").joinpath("data", *parts)))


def load_toml(path: str | Path) -> dict:
    """Read a TOML file.  Every way it can fail is a one-line ConfigError naming the file: it
    does not exist, is a directory, cannot be read, is not UTF-8 text (with the byte offset), or
    is not valid TOML (with line and column)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(path, "<file>", str(path), "file does not exist") from None
    except IsADirectoryError:
        raise ConfigError(path, "<file>", str(path), "a file, not a directory") from None
    except PermissionError:
        raise ConfigError(path, "<file>", str(path), "a file this user may read (permission denied)") from None
    except OSError as exc:
        raise ConfigError(path, "<file>", str(path), f"a readable file ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise ConfigError(path, "<encoding>", f"byte 0x{data[exc.start]:02x} at line {line}",
                          "UTF-8 text (TOML files are UTF-8)") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "<syntax>", str(exc), "valid TOML") from None


# the unit a key's suffix names (DESIGN.md: "other units in names"), for error messages
_UNITS = (("_us", "us"), ("_ms", "ms"), ("_s", "s"), ("_hz", "Hz"), ("_m_s", "m/s"), ("_deg_s", "deg/s"),
          ("_rad_s", "rad/s"), ("_mm", "mm"), ("_m", "m"), ("_deg", "deg"), ("_rad", "rad"), ("_n", "N"),
          ("_nm", "N m"), ("_kgf", "kgf"), ("_lbf", "lbf"), ("_kg", "kg"), ("_a", "A"), ("_v", "V"),
          ("_px", "px"), ("_pct", "%"), ("_bytes", "bytes"))


def unit_of(key: str) -> str:
    """The unit a key names by its suffix (``threshold_s`` -> ``s``), or ""."""
    k = key.rsplit(".", 1)[-1].split("[", 1)[0].lower()
    for suffix, unit in sorted(_UNITS, key=lambda su: -len(su[0])):
        if k.endswith(suffix):
            return unit
    return ""


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest of ``choices``, or ""."""
    close = difflib.get_close_matches(str(word), [str(c) for c in choices], n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def unknown_key_error(file, prefix: str, key: str, value: Any, known: Iterable[str], error: type = ConfigError):
    """The error for a key nobody reads: names it, says what is allowed, suggests the closest."""
    known = sorted(str(k) for k in known)
    hint = did_you_mean(key, known)
    allowed = ("an unknown key" + hint + "; allowed here: " + (", ".join(known) if known else "no keys"))
    return error(file, f"{prefix}{key}", summarise(value), allowed)


def summarise(value: Any, limit: int = 60) -> Any:
    """A value as shown in an error message: itself when short, else a short description (type,
    size and the first characters), so a huge value is never echoed."""
    if isinstance(value, (bool, int, float)) or value is None:
        return value
    try:
        text = repr(value)
    except Exception:
        text = f"<{type(value).__name__}>"
    if len(text) <= limit:
        return value
    size = f"{len(value)} items" if isinstance(value, (list, tuple, dict)) else (
        f"{len(value)} characters" if isinstance(value, str) else f"{len(text)} characters")
    return _Summary(f"{text[:limit // 2]}... ({type(value).__name__} of {size})")


class _Summary(str):
    """A summarised value: shown as is, without quotes."""

    def __repr__(self) -> str:
        return str(self)


@dataclass
class Section:
    """A view of one TOML table that knows where it came from, for error messages.

    ``Section(doc, file).sub("vehicle").number("mass_kg", lo=0)`` either returns a validated
    value or raises a ConfigError ``file: vehicle.mass_kg = -1: a number > 0``.  ``error`` is the
    ConfigError class raised (a driver's options raise ``liva_fsw.core.ports.DriverOptionError``);
    tables below this one (``sub``) raise the same.
    """

    table: dict
    file: str | Path | None = None
    prefix: str = ""
    error: type = ConfigError
    _used: set = field(default_factory=set, repr=False, compare=False)
    _children: list = field(default_factory=list, repr=False, compare=False)

    def _key(self, key: str) -> str:
        return f"{self.prefix}{key}"

    # -- unknown keys: every key of a table must be read by its loader ---------------------
    def use(self, *keys: str) -> "Section":
        """Mark keys as known without reading them (documentation, tool metadata)."""
        self._used.update(keys)
        return self

    def known(self) -> set[str]:
        return set(self._used)

    def finish(self) -> None:
        """Raise this section's error for the first key (here or in any table read through
        :meth:`sub` / :meth:`sub_list`) that no loader read: ``FILE: KEY = VALUE: an unknown
        key (did you mean 'x'?); allowed here: ...``.  Every loader calls it at its end, so a
        misspelled key is an error, never silently a default."""
        for k in self.table:
            if k not in self._used:
                raise unknown_key_error(self.file, self.prefix, k, self.table[k], self._used, self.error)
        for ch in self._children:
            ch.finish()

    def fail(self, key: str, value: Any, allowed: str):
        """Raise this section's error for ``key``: ``FILE: PREFIX.KEY = VALUE: allowed``."""
        raise self.error(self.file, self._key(key), value, allowed)

    def has(self, key: str) -> bool:
        self._used.add(key)          # asked about: a key this loader knows
        return key in self.table

    def raw(self, key: str, default: Any = _MISSING) -> Any:
        self._used.add(key)
        if key in self.table:
            return self.table[key]
        if default is _MISSING:
            near = difflib.get_close_matches(key, [str(k) for k in self.table if k not in self._used], n=1, cutoff=0.6)
            self.fail(key, _MISSING, "this key is required" + (f" (is '{near[0]}' a misspelling of it?)" if near else ""))
        return default

    def sub(self, key: str, default: Any = _MISSING) -> "Section":
        val = self.raw(key, default if default is _MISSING else None)
        if val is None:
            val = {} if default is _MISSING else default
        if not isinstance(val, dict):
            self.fail(key, val, "a table")
        child = Section(val, self.file, f"{self._key(key)}.", self.error)
        self._children.append(child)
        return child

    def sub_list(self, key: str) -> list["Section"]:
        val = self.raw(key)
        if not isinstance(val, list) or not all(isinstance(v, dict) for v in val):
            self.fail(key, val, "an array of tables")
        out = [Section(v, self.file, f"{self._key(key)}[{i}].", self.error) for i, v in enumerate(val)]
        self._children.extend(out)
        return out

    def number(self, key: str, default: Any = _MISSING, *, lo: float | None = None,
               hi: float | None = None, lo_open: bool = False, hi_open: bool = False) -> float:
        val = self.raw(key, default)
        return check_number(val, self.file, self._key(key), lo=lo, hi=hi,
                            lo_open=lo_open, hi_open=hi_open, error=self.error)

    def integer(self, key: str, default: Any = _MISSING, *, lo: int | None = None,
                hi: int | None = None) -> int:
        val = self.raw(key, default)
        if isinstance(val, bool) or not isinstance(val, int):
            self.fail(key, val, "an integer")
        if (lo is not None and val < lo) or (hi is not None and val > hi):
            u = unit_of(self._key(key))
            u = f" {u}" if u else ""
            self.fail(key, val, (f"an integer in [{lo}, {hi}]" if lo is not None and hi is not None
                                 else (f"an integer >= {lo}" if lo is not None else f"an integer <= {hi}")) + u)
        return val

    def boolean(self, key: str, default: Any = _MISSING) -> bool:
        val = self.raw(key, default)
        if not isinstance(val, bool):
            self.fail(key, val, "true or false")
        return val

    def string(self, key: str, default: Any = _MISSING, *, choices: Iterable[str] | None = None) -> str:
        val = self.raw(key, default)
        if not isinstance(val, str):
            self.fail(key, val, "a string")
        if choices is not None:
            choices = list(choices)
            if val not in choices:
                self.fail(key, val, "one of " + ", ".join(choices) + did_you_mean(val, choices))
        return val

    def choice(self, key: str, default: Any = _MISSING, *, choices: Iterable[Any]) -> Any:
        """A value among ``choices`` (numbers or strings; the default may lie outside them)."""
        val = self.raw(key, default)
        choices = list(choices)
        if key in self.table and val not in choices:
            self.fail(key, val, "one of " + ", ".join(map(str, choices)))
        return val

    def vector(self, key: str, n: int | None = None, default: Any = _MISSING, *,
               lo: float | None = None, hi: float | None = None) -> np.ndarray:
        val = self.raw(key, default)
        return check_vector(val, self.file, self._key(key), n, lo=lo, hi=hi, error=self.error)


def check_number(val: Any, file, key: str, *, lo=None, hi=None, lo_open=False, hi_open=False,
                 error: type = ConfigError) -> float:
    """Validate one finite real number inside optional bounds."""
    if isinstance(val, bool) or not isinstance(val, (int, float)):
        raise error(file, key, val, "a number")
    val = float(val)
    if not math.isfinite(val):
        raise error(file, key, val, "a finite number")
    bad_lo = lo is not None and (val <= lo if lo_open else val < lo)
    bad_hi = hi is not None and (val >= hi if hi_open else val > hi)
    if bad_lo or bad_hi:
        lo_s = "(-inf" if lo is None else ("(" if lo_open else "[") + f"{lo:g}"
        hi_s = "inf)" if hi is None else f"{hi:g}" + (")" if hi_open else "]")
        u = unit_of(key)
        raise error(file, key, val, f"a number in {lo_s}, {hi_s}" + (f" {u}" if u else ""))
    return val


def check_vector(val: Any, file, key: str, n: int | None = None, *, lo=None, hi=None,
                 error: type = ConfigError) -> np.ndarray:
    """Validate an array of finite numbers (optionally of length n and inside bounds)."""
    if not isinstance(val, list):
        raise error(file, key, val, f"an array of {n if n else 'some'} numbers")
    if n is not None and len(val) != n:
        raise error(file, key, val, f"an array of exactly {n} numbers (got {len(val)})")
    out = np.empty(len(val))
    for i, v in enumerate(val):
        out[i] = check_number(v, file, f"{key}[{i}]", lo=lo, hi=hi, error=error)
    return out
