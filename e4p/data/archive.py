"""Safe unpacking of dataset archives (zip, tar) into a scratch folder.

Uploads come from stations we do not control: an archive entry may try to
escape the folder (`../x`, `/etc/x`), be a link, or declare far more bytes
than it holds compressed (a zip bomb). Each is refused before anything is
written, and nothing is written past the byte limit. A LeRobot dataset's
camera streams (`videos/`, `images/`) and hidden folders (a Hub clone's `.git/`)
are skipped: the readers never open them.
"""

from __future__ import annotations

import os
import shutil
import tarfile
import zipfile
from pathlib import Path, PurePosixPath

from .errors import DatasetError, disk_full

# Ratios above this are not seen in real Parquet or zarr data, which is
# already compressed; they are the signature of a zip bomb.
MAX_COMPRESSION_RATIO = 200
DEFAULT_MAX_UNPACKED = 64 * 2**30
# LeRobot keeps its camera streams here (videos/ as MP4, images/ before encoding): often
# most of a dataset's bytes, and nothing e4p reads, so they are neither unpacked nor packed
MEDIA_DIRS = frozenset({"videos", "images"})


def is_media(relpath: str | PurePosixPath) -> bool:
    """Whether a path inside a dataset, or inside the one folder an archive wraps it in,
    lies in a LeRobot media folder beside data/ and meta/."""
    parts = PurePosixPath(str(relpath).replace("\\", "/")).parts
    root = ("data", "meta")
    if parts and parts[0] in MEDIA_DIRS:  # videos/… at the top, unless "videos" wraps the dataset
        return len(parts) < 2 or parts[1] not in root
    return len(parts) > 2 and parts[0] not in root and parts[1] in MEDIA_DIRS  # name/videos/…


def never_read(relpath: str | PurePosixPath) -> bool:
    """Whether a path inside a dataset (or inside the folder an archive wraps it in) is one no
    reader opens: a LeRobot media folder, or anything inside a hidden folder (a dataset cloned
    from the Hugging Face Hub with git holds its files again in .git/lfs/objects, and one
    downloaded there a .cache/huggingface/) or macOS's __MACOSX/. Zarr's own .zarray and .zattrs
    are hidden files, not folders, and stay."""
    parts = PurePosixPath(str(relpath).replace("\\", "/")).parts
    return is_media(relpath) or any(p.startswith(".") or p == "__MACOSX" for p in parts[:-1])


def _check_member_name(archive: str, name: str) -> PurePosixPath:
    p = PurePosixPath(name.replace("\\", "/"))
    if p.is_absolute() or name.startswith(("/", "\\")) or (len(name) > 1 and name[1] == ":"):
        raise DatasetError(f"archive entry {name!r} has an absolute path; entries must be relative", file=archive)
    if ".." in p.parts:
        raise DatasetError(f"archive entry {name!r} climbs out of the archive with '..'", file=archive)
    return p


def _refuse_clashes(archive: str, entries: list[tuple[str, bool]]) -> None:
    """Refuse an archive that holds one path as a file and as a folder (`ds/data` and
    `ds/data/file-000.parquet`): unpacking it failed on the folder's mkdir, an OSError that
    left the upload a 500."""
    files = {_check_member_name(archive, name): name for name, is_dir in entries if not is_dir}
    for name, is_dir in entries:
        p = _check_member_name(archive, name)
        for folder in ([p] if is_dir else []) + list(p.parents):
            if folder in files:
                raise DatasetError(f"archive entry {name!r} lies in {files[folder]!r}, which the archive also holds "
                                   "as a file: one path cannot be both", file=archive)


def archive_kind(path: Path) -> str | None:
    """'zip', 'tar' or None, from the file's content rather than its name."""
    if zipfile.is_zipfile(path):
        return "zip"
    try:
        if tarfile.is_tarfile(path):
            return "tar"
    except OSError:
        pass
    return None


def zip_names(path: Path) -> list[str]:
    with zipfile.ZipFile(path) as zf:
        return zf.namelist()


def unpack(path: Path, dest: Path, *, max_bytes: int = DEFAULT_MAX_UNPACKED, label: str | None = None) -> Path:
    """Unpack archive `path` into the new folder `dest`, after checking every entry.

    Returns the dataset root: `dest` itself, or its single top-level folder when
    the archive wraps everything in one (as `zip -r name.zip name/` does).
    """
    kind = archive_kind(path)
    label = label or path.name
    dest.mkdir(parents=True, exist_ok=False)
    try:
        if kind == "zip":
            _unpack_zip(path, dest, label, max_bytes)
        elif kind == "tar":
            _unpack_tar(path, dest, label, max_bytes)
        else:
            raise DatasetError("not a zip or tar archive", file=label)
    except Exception:
        shutil.rmtree(dest, ignore_errors=True)
        raise
    entries = [e for e in dest.iterdir() if not e.name.startswith((".", "__MACOSX"))]
    if len(entries) == 1 and entries[0].is_dir():
        return entries[0]
    return dest


def _unpack_zip(path: Path, dest: Path, label: str, max_bytes: int) -> None:
    try:
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile as e:
        raise DatasetError(f"unreadable zip archive: {e}", file=label) from None
    with zf:
        infos = zf.infolist()
        for info in infos:
            _check_member_name(label, info.filename)
        infos = [info for info in infos if not never_read(info.filename)]  # checked, but never unpacked
        _refuse_clashes(label, [(info.filename, info.is_dir()) for info in infos])
        total = 0
        for info in infos:
            total += info.file_size
            if info.compress_size and info.file_size / info.compress_size > MAX_COMPRESSION_RATIO and info.file_size > 2**20:
                raise DatasetError(
                    f"archive entry {info.filename!r} expands {info.file_size / info.compress_size:.0f}x; "
                    "refusing it as a likely zip bomb", file=label)
        if total > max_bytes:
            raise DatasetError(f"archive declares {total} bytes unpacked, above the limit of {max_bytes} bytes",
                               file=label)
        written = 0
        for info in infos:
            target = dest / _check_member_name(label, info.filename)
            if info.is_dir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            try:
                with zf.open(info) as src, open(target, "wb") as out:
                    # copy with a running count: a forged header cannot make us write past the limit
                    while block := src.read(1 << 20):
                        written += len(block)
                        if written > max_bytes:
                            raise DatasetError(f"archive unpacks to more than {max_bytes} bytes", file=label)
                        out.write(block)
            except (zipfile.BadZipFile, EOFError, OSError) as e:
                if disk_full(e):
                    raise
                raise DatasetError(f"archive entry {info.filename!r} is corrupt: {e}", file=label) from None


def _unpack_tar(path: Path, dest: Path, label: str, max_bytes: int) -> None:
    try:
        tf = tarfile.open(path)
    except (tarfile.TarError, OSError) as e:
        raise DatasetError(f"unreadable tar archive: {e}", file=label) from None
    with tf:
        try:
            members = tf.getmembers()
        except (tarfile.TarError, EOFError, OSError) as e:
            raise DatasetError(f"tar archive is truncated or corrupt: {e}", file=label) from None
        for m in members:
            _check_member_name(label, m.name)
            if not (m.isfile() or m.isdir()):
                raise DatasetError(f"archive entry {m.name!r} is a link or device; only files and folders are accepted "
                                   "(a Hugging Face snapshot folder is links into its cache: pack it with tar -h, "
                                   "which follows them, or give the folder itself to e4p upload)", file=label)
        members = [m for m in members if not never_read(m.name)]  # checked, but never unpacked
        _refuse_clashes(label, [(m.name, m.isdir()) for m in members])
        total = sum(m.size for m in members)
        if total > max_bytes:
            raise DatasetError(f"archive declares {total} bytes unpacked, above the limit of {max_bytes} bytes",
                               file=label)
        for m in members:
            target = dest / _check_member_name(label, m.name)
            if m.isdir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            src = tf.extractfile(m)
            try:
                with src, open(target, "wb") as out:
                    shutil.copyfileobj(src, out, 1 << 20)
            except (tarfile.TarError, EOFError, OSError) as e:
                if disk_full(e):
                    raise
                raise DatasetError(f"archive entry {m.name!r} is truncated: {e}", file=label) from None
            os.chmod(target, 0o644)
