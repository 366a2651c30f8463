"""The FMU file itself: checked before anything is written, extracted with fmpy (only what an instance needs),
its model description read and validated, its binary for this platform found or built from sources/. The zip
checks (`check_zip`) are those of an .ssp too (cosim.ssp); `check_archive` adds the FMU's modelDescription.xml.

Archive limits (`ArchiveLimits`) guard against archive bombs: the zip directory's declared sizes are checked
before anything is extracted, and Python's zipfile never inflates an entry past its declared size (a lying
directory ends in a CRC error, not a full disk). Defaults: 2 GiB uncompressed in all, a compression ratio of
at most 200 for any entry over 1 MiB, 10 000 entries; raise them with `FMUPlant(archive_limits=...)`, the
environment variables EMPC_COSIM_FMU_MAX_SIZE (bytes), EMPC_COSIM_FMU_MAX_RATIO, EMPC_COSIM_FMU_MAX_ENTRIES,
or `cosim --fmu-limit size=...,ratio=...,entries=...`. (`--fmu-limit elements=N`, $EMPC_COSIM_FMU_MAX_ELEMENTS, is
the FMI 3 array elements an FMU may declare: cosim.plants.catalogue.check_elements.)
"""
from __future__ import annotations

import math
import os
import shutil
import stat
import subprocess
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Callable, Literal, Mapping, Sequence

from fmpy import extract, platform, platform_tuple, sharedLibraryExtension
from fmpy.build import build_platform_binary
from fmpy.model_description import ModelDescription, ValidationError, read_model_description

from cosim.errors import FMUFileError, FMUPlatformError, OptionError, SSPFileError
from cosim.plants.description import check_references, check_semantics, lenient

SUPPORTED_FMI_VERSIONS = ("2.0", "3.x")
READABLE_COMPRESSION = (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA)
RATIO_FLOOR = 1 << 20         # bytes: smaller entries are not held to max_ratio (their damage is bounded)
LIMIT_ENV = {"size": "EMPC_COSIM_FMU_MAX_SIZE", "ratio": "EMPC_COSIM_FMU_MAX_RATIO",
             "entries": "EMPC_COSIM_FMU_MAX_ENTRIES",
             "elements": "EMPC_COSIM_FMU_MAX_ELEMENTS"}  # array elements: cosim.plants.catalogue.check_elements
ArchiveKind = Literal["FMU", "SSP"]
ARCHIVE_ERRORS: dict[str, type[FMUFileError]] = {"FMU": FMUFileError, "SSP": SSPFileError}


@dataclass(frozen=True)
class ArchiveLimits:
    """What an FMU archive may unpack to, checked against its zip directory before anything is extracted.

    max_size: bytes of all entries together, uncompressed. max_ratio: uncompressed / compressed size of any
    one entry larger than RATIO_FLOOR (1 MiB). max_entries: entries in the archive (folders included).
    """

    max_size: int = 2 << 30
    max_ratio: float = 200.0
    max_entries: int = 10_000

    def __post_init__(self) -> None:
        for name in ("max_size", "max_ratio", "max_entries"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value)
                                                                                     and value > 0):
                raise OptionError(f"ArchiveLimits {name}={value!r}; it must be a positive finite number")

    @classmethod
    def from_env(cls, environ: Mapping[str, str] = os.environ) -> ArchiveLimits:
        """The defaults, each replaced by its environment variable when set (see the module docstring)."""
        fields = {"size": ("max_size", int), "ratio": ("max_ratio", float), "entries": ("max_entries", int)}
        values = {}
        for key, variable in LIMIT_ENV.items():
            text = environ.get(variable)
            if text and key in fields:
                name, kind = fields[key]
                try:
                    values[name] = kind(float(text)) if kind is int else kind(text)
                except (ValueError, OverflowError):
                    raise OptionError(f"{variable}={text!r} is not a number; it sets ArchiveLimits.{name}") from None
        return cls(**values)

    def check(self, path: Path, infos: Sequence[zipfile.ZipInfo], kind: ArchiveKind = "FMU") -> None:
        """FMUFileError (SSPFileError for an SSP) naming the entry (or the count) that exceeds a limit, and how
        to raise it."""
        error, how = ARCHIVE_ERRORS[kind], f"; if the {kind} is trusted, raise the limit with cosim --fmu-limit or $"
        if len(infos) > self.max_entries:
            raise error(f"{path}: {len(infos)} archive entries, more than the limit of {self.max_entries}"
                        f"{how}{LIMIT_ENV['entries']}; nothing extracted")
        total = 0
        for info in infos:
            if info.file_size > RATIO_FLOOR and info.file_size > self.max_ratio * max(info.compress_size, 1):
                raise error(f"{path}: entry {info.filename!r} unpacks {info.compress_size} bytes to "
                            f"{info.file_size} (ratio {info.file_size / max(info.compress_size, 1):.0f}, "
                            f"limit {self.max_ratio:g}): an archive bomb?{how}{LIMIT_ENV['ratio']}; "
                            f"nothing extracted")
            total += info.file_size
            if total > self.max_size:
                raise error(f"{path}: the entries unpack to more than {self.max_size} bytes (the limit; reached "
                            f"at entry {info.filename!r}){how}{LIMIT_ENV['size']}; nothing extracted")


def check_archive(path: Path, limits: ArchiveLimits | None = None) -> list[str]:
    """An FMU's archive: the zip checks of `check_zip`, and a modelDescription.xml at its top level; return the
    entry names."""
    names = check_zip(path, limits, "FMU")
    if "modelDescription.xml" not in names:
        raise FMUFileError(f"{path}: no modelDescription.xml at the top level of the archive")
    return names


def check_zip(path: Path, limits: ArchiveLimits | None = None, kind: ArchiveKind = "FMU") -> list[str]:
    """The checks every archive gets, an .fmu or an .ssp (`kind`, which the messages and the error class name):
    refuse a missing, unreadable or truncated file, a non-zip, any entry that could land outside the extraction
    folder, or one beyond `limits` (default: ArchiveLimits.from_env()); return the entry names."""
    _check_file(path, kind)
    error = ARCHIVE_ERRORS[kind]
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
    except (zipfile.BadZipFile, OSError) as e:
        raise error(f"{str(path)!r}: cannot read the zip archive: {e}") from e
    for info in infos:
        _check_entry(path, info, kind)
    (limits or ArchiveLimits.from_env()).check(path, infos, kind)
    return [i.filename for i in infos]


def _check_file(path: Path, kind: ArchiveKind) -> None:
    """The file exists, is a regular readable file and a whole zip archive."""
    error, suffix = ARCHIVE_ERRORS[kind], f".{kind.lower()}"
    if not path.exists():
        raise error(f"{kind} file {str(path)!r} does not exist")
    if path.is_dir():
        raise error(f"{kind} {str(path)!r} is a directory; give the {suffix} file itself (a zip archive), "
                    f"not an extracted {kind} folder")
    if not path.is_file():
        raise error(f"{kind} {str(path)!r} is not a regular file (an {suffix} is a zip archive)")
    if not os.access(path, os.R_OK):
        raise error(f"{kind} file {str(path)!r} is not readable by this process (mode "
                    f"{stat.filemode(path.stat().st_mode)}, owner uid {path.stat().st_uid}); it must be "
                    f"readable, e.g. chmod u+r")
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as e:
        raise error(f"{kind} file {str(path)!r} cannot be read: {e}") from e
    if not zipfile.is_zipfile(path):
        if head == b"PK\x03\x04":
            raise error(f"{str(path)!r} is truncated or corrupt: it starts like a zip archive but has no central "
                        f"directory at its end ({path.stat().st_size} bytes); copy or build the {kind} again")
        raise error(f"{str(path)!r} is not an {kind}: not a zip archive")


def _check_entry(path: Path, info: zipfile.ZipInfo, kind: ArchiveKind) -> None:
    """An entry that stays inside the extraction folder and can be read: no absolute path, '..', symbolic
    link, encryption or unreadable compression."""
    error, name = ARCHIVE_ERRORS[kind], info.filename
    parts = PurePosixPath(name).parts
    if name.startswith("/") or "\\" in name or (len(name) > 1 and name[1] == ":"):
        raise error(f"{path}: unsafe entry {name!r} (absolute path or drive letter); nothing extracted")
    if ".." in parts:
        raise error(f"{path}: unsafe entry {name!r} points outside the {kind} folder; nothing extracted")
    if stat.S_ISLNK(info.external_attr >> 16):
        raise error(f"{path}: unsafe entry {name!r} is a symbolic link; nothing extracted")
    if info.flag_bits & 0x1:
        raise error(f"{path}: entry {name!r} is encrypted; an {kind}'s entries are plain; nothing extracted")
    if info.compress_type not in READABLE_COMPRESSION:
        raise error(f"{path}: entry {name!r} uses zip compression method {info.compress_type}, which cannot be "
                    f"read (readable: stored, deflate, bzip2, lzma); nothing extracted")


def extract_entries(path: Path, unzipdir: Path, include: Callable[[str], bool], kind: ArchiveKind = "FMU") -> None:
    """fmpy's extract, with a corrupt entry (bad CRC, broken deflate stream) an FMUFileError (SSPFileError)
    naming the file."""
    error = ARCHIVE_ERRORS[kind]
    try:
        extract(path, unzipdir, include=include)
    except (zipfile.BadZipFile, zlib.error, EOFError) as e:
        raise error(f"{path}: the archive is corrupt, extracting {bad_entry(path, include) or 'it'} failed: {e}; "
                    f"copy or build the {kind} again") from e
    except OSError as e:
        raise error(f"{path}: extracting to {unzipdir} failed: {e}") from e


def extract_flat(path: Path, folder: Path, entries: Sequence[str], kind: ArchiveKind = "SSP") -> dict[str, Path]:
    """These entries of the archive written straight into `folder` under their file names, as entry -> file:
    no subfolder made (on some file systems each folder's removal costs milliseconds). The file names must be
    distinct; an entry the archive lacks is left out; a corrupt one is an FMUFileError (SSPFileError) naming it."""
    error, files = ARCHIVE_ERRORS[kind], {}
    with zipfile.ZipFile(path) as zf:
        present = set(zf.namelist())
        for entry in entries:
            if entry not in present:
                continue
            files[entry] = target = folder / PurePosixPath(entry).name
            try:
                with zf.open(entry) as source, open(target, "xb") as copy:
                    shutil.copyfileobj(source, copy)
            except (zipfile.BadZipFile, zlib.error, EOFError) as e:
                raise error(f"{path}: the archive is corrupt, extracting entry {entry!r} failed: {e}; copy or "
                            f"build the {kind} again") from e
            except OSError as e:
                raise error(f"{path}: extracting to {folder} failed: {e}") from e
    return files


def bad_entry(path: Path, include: Callable[[str], bool]) -> str | None:
    """The first entry (of those `include` selects) that cannot be read back intact, as 'entry NAME'."""
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            if include(info.filename) and not info.is_dir():
                try:
                    with zf.open(info) as f:
                        while f.read(1 << 20):
                            pass
                except (zipfile.BadZipFile, zlib.error, EOFError):
                    return f"entry {info.filename!r}"
    return None


def read_description(path: Path, validate: bool = True) -> ModelDescription:
    """fmpy's read_model_description with one-line errors naming the file, plus our checks
    (cosim.plants.description) and plain-file-name modelIdentifiers; FMI 2.0 and 3.x only.

    validate: fmpy's schema and model description validation (its validate=); a problem the numbers do not
    depend on is a warning (`description.lenient`). Our own checks, which guard the numbers, always run."""
    check_references(path)
    try:
        md = read_model_description(path, validate=validate)
    except ValidationError as e:
        refused = lenient(path, e.problems)
        if refused:
            raise FMUFileError(f"{path}: invalid modelDescription.xml: {'; '.join(refused)} (fmpy's validation; "
                               f"validate=False, or cosim --no-validate, skips it)") from e
        md = read_model_description(path, validate=False)
    except Exception as e:  # lxml syntax errors and plain Exception land here
        detail = " ".join(str(e).split()) or type(e).__name__
        raise FMUFileError(f"{path}: invalid modelDescription.xml: {detail}") from e
    if not (md.fmiVersion == "2.0" or md.fmiVersion.startswith("3.")):
        raise FMUFileError(f"{path}: fmiVersion={md.fmiVersion!r} is not supported; supported FMI versions: "
                           f"{', '.join(SUPPORTED_FMI_VERSIONS)}")
    for kind, itf in (("ModelExchange", md.modelExchange), ("CoSimulation", md.coSimulation)):
        if itf is not None:
            check_identifier(path, kind, itf.modelIdentifier)
    check_semantics(path, md)
    return md


def check_identifier(path: Path, kind: str, identifier: str | None) -> None:
    """The modelIdentifier names the shared library inside the FMU: a plain file name, nothing that could
    point elsewhere (a path, '..', a drive)."""
    text = identifier or ""
    if not text or text in (".", "..") or any(c in text for c in "/\\:\0") or text != text.strip():
        raise FMUFileError(f"{path}: <{kind} modelIdentifier={text!r}> is not a plain file name; it names the "
                           f"shared library binaries/<platform>/<modelIdentifier> inside the FMU (letters, digits, "
                           f"'_', as a C identifier)")


def platforms(names: Sequence[str]) -> list[str]:
    """The binaries/<platform> folders holding a file, plus 'sources' when C sources are present."""
    found = sorted({n.split("/")[1] for n in names
                    if n.startswith("binaries/") and n.count("/") >= 2 and not n.endswith("/")})
    if any(n.startswith("sources/") and n.endswith((".c", ".cpp")) for n in names):
        found.append("sources")
    return found


def ensure_binary(path: Path, md: ModelDescription, identifier: str, unzipdir: Path, names: list[str]) -> Path:
    """The shared library for this platform, built from `sources/` with fmpy (CMake) when it is missing."""
    folder = platform_tuple if not md.fmiVersion.startswith("2.") else platform
    check_identifier(path, "modelIdentifier", identifier)
    library = unzipdir / "binaries" / folder / f"{identifier}{sharedLibraryExtension}"
    if library.is_file():
        return inside(path, library, unzipdir)
    have = ", ".join(platforms(names)) or "none"
    if md.buildConfigurations and any(n.startswith("sources/") for n in names):
        extract_entries(path, unzipdir, lambda n: n.startswith("sources/"))
    if not md.buildConfigurations or not (unzipdir / "sources").is_dir():
        raise FMUPlatformError(f"{path}: no binary for this platform (binaries/{folder}/{library.name}); the FMU "
                               f"has: {have}{_misnamed(names, folder, library.name)}")
    if shutil.which("cmake") is None:
        raise FMUPlatformError(f"{path}: no binary for binaries/{folder}; it has sources, but building them needs "
                               f"cmake on PATH (pip install cmake) and a C compiler. The FMU has: {have}")
    try:
        build_platform_binary(unzipdir)
    except (subprocess.CalledProcessError, OSError) as e:
        raise FMUPlatformError(f"{path}: building binaries/{folder} from sources with fmpy/cmake failed: {e}") from e
    if not library.is_file():
        raise FMUPlatformError(f"{path}: building from sources did not produce binaries/{folder}/{library.name}")
    return inside(path, library, unzipdir)


def _misnamed(names: Sequence[str], folder: str, expected: str) -> str:
    """What binaries/<folder>/ holds instead of the expected library, as a message suffix ('' when empty)."""
    held = sorted(n.split("/", 2)[2] for n in names
                  if n.startswith(f"binaries/{folder}/") and not n.endswith("/") and n.count("/") == 2)
    if not held:
        return ""
    return (f"; binaries/{folder}/ holds {', '.join(held)}, but the binary must be named after the "
            f"modelIdentifier: {expected}")


def inside(path: Path, library: Path, unzipdir: Path) -> Path:
    """`library` if it resolves (symbolic links followed) to a file in the extraction folder, else FMUFileError."""
    if not library.resolve().is_relative_to(unzipdir.resolve()):
        raise FMUFileError(f"{path}: the shared library {library} resolves to {library.resolve()}, outside the "
                           f"FMU's extraction folder; refused")
    return library


def needed_at_run_time(name: str) -> bool:
    """The archive entries an instance may use: binaries, resources and the model description (not sources/,
    documentation/, ...; FMI 3 keeps extra/ for tools, also skipped)."""
    return name.startswith(("binaries/", "resources/")) or name == "modelDescription.xml"
