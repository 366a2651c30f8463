"""The FMU file itself: checked before anything is written, extracted with fmpy (only what an instance needs),
its model description read and validated, its binary for this platform found or built from sources/."""
from __future__ import annotations

import os
import shutil
import stat
import subprocess
import zipfile
import zlib
from pathlib import Path, PurePosixPath
from typing import Callable, Sequence

from fmpy import extract, platform, platform_tuple, sharedLibraryExtension
from fmpy.build import build_platform_binary
from fmpy.model_description import ModelDescription, read_model_description

from cosim.errors import FMUFileError, FMUPlatformError

SUPPORTED_FMI_VERSIONS = ("2.0", "3.x")


def check_archive(path: Path) -> list[str]:
    """Refuse a missing, unreadable or truncated file, a non-zip, or any entry that could land outside the
    extraction folder; return the entry names."""
    if not path.exists():
        raise FMUFileError(f"FMU file {str(path)!r} does not exist")
    if path.is_dir():
        raise FMUFileError(f"FMU {str(path)!r} is a directory; give the .fmu file itself (a zip archive), "
                           f"not an extracted FMU folder")
    if not path.is_file():
        raise FMUFileError(f"FMU {str(path)!r} is not a regular file (an .fmu is a zip archive)")
    if not os.access(path, os.R_OK):
        raise FMUFileError(f"FMU file {str(path)!r} is not readable by this process (mode "
                           f"{stat.filemode(path.stat().st_mode)}, owner uid {path.stat().st_uid}); it must be "
                           f"readable, e.g. chmod u+r")
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as e:
        raise FMUFileError(f"FMU file {str(path)!r} cannot be read: {e}") from e
    if not zipfile.is_zipfile(path):
        if head == b"PK\x03\x04":
            raise FMUFileError(f"{str(path)!r} is truncated or corrupt: it starts like a zip archive but has no "
                               f"central directory at its end ({path.stat().st_size} bytes); copy or build the FMU "
                               f"again")
        raise FMUFileError(f"{str(path)!r} is not an FMU: not a zip archive")
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
    except (zipfile.BadZipFile, OSError) as e:
        raise FMUFileError(f"{str(path)!r}: cannot read the zip archive: {e}") from e
    for info in infos:
        name = info.filename
        parts = PurePosixPath(name).parts
        if name.startswith("/") or "\\" in name or (len(name) > 1 and name[1] == ":"):
            raise FMUFileError(f"{path}: unsafe entry {name!r} (absolute path or drive letter); nothing extracted")
        if ".." in parts:
            raise FMUFileError(f"{path}: unsafe entry {name!r} points outside the FMU folder; nothing extracted")
        if stat.S_ISLNK(info.external_attr >> 16):
            raise FMUFileError(f"{path}: unsafe entry {name!r} is a symbolic link; nothing extracted")
    names = [i.filename for i in infos]
    if "modelDescription.xml" not in names:
        raise FMUFileError(f"{path}: no modelDescription.xml at the top level of the archive")
    return names


def extract_entries(path: Path, unzipdir: Path, include: Callable[[str], bool]) -> None:
    """fmpy's extract, with a corrupt entry (bad CRC, broken deflate stream) an FMUFileError naming the file."""
    try:
        extract(path, unzipdir, include=include)
    except (zipfile.BadZipFile, zlib.error, EOFError) as e:
        raise FMUFileError(f"{path}: the archive is corrupt, extracting {bad_entry(path, include) or 'it'} "
                           f"failed: {e}; copy or build the FMU again") from e
    except OSError as e:
        raise FMUFileError(f"{path}: extracting to {unzipdir} failed: {e}") from e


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


def read_description(path: Path) -> ModelDescription:
    """fmpy's read_model_description (schema-validated) with errors naming the file; FMI 2.0 and 3.x only."""
    try:
        md = read_model_description(path, validate=True)
    except Exception as e:  # lxml syntax errors, fmpy ValidationError and plain Exception all land here
        raise FMUFileError(f"{path}: invalid modelDescription.xml: {e}") from e
    if not (md.fmiVersion == "2.0" or md.fmiVersion.startswith("3.")):
        raise FMUFileError(f"{path}: fmiVersion={md.fmiVersion!r} is not supported; supported FMI versions: "
                           f"{', '.join(SUPPORTED_FMI_VERSIONS)}")
    return md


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
    library = unzipdir / "binaries" / folder / f"{identifier}{sharedLibraryExtension}"
    if library.is_file():
        return library
    have = ", ".join(platforms(names)) or "none"
    if md.buildConfigurations and any(n.startswith("sources/") for n in names):
        extract_entries(path, unzipdir, lambda n: n.startswith("sources/"))
    if not md.buildConfigurations or not (unzipdir / "sources").is_dir():
        raise FMUPlatformError(f"{path}: no binary for this platform (binaries/{folder}/{library.name}); the FMU "
                               f"has: {have}")
    if shutil.which("cmake") is None:
        raise FMUPlatformError(f"{path}: no binary for binaries/{folder}; it has sources, but building them needs "
                               f"cmake on PATH (pip install cmake) and a C compiler. The FMU has: {have}")
    try:
        build_platform_binary(unzipdir)
    except (subprocess.CalledProcessError, OSError) as e:
        raise FMUPlatformError(f"{path}: building binaries/{folder} from sources with fmpy/cmake failed: {e}") from e
    if not library.is_file():
        raise FMUPlatformError(f"{path}: building from sources did not produce binaries/{folder}/{library.name}")
    return library


def needed_at_run_time(name: str) -> bool:
    """The archive entries an instance may use: binaries, resources and the model description (not sources/,
    documentation/, ...; FMI 3 keeps extra/ for tools, also skipped)."""
    return name.startswith(("binaries/", "resources/")) or name == "modelDescription.xml"
