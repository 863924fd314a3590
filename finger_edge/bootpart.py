"""The FAT boot partition of a Raspberry Pi OS disk image or SD card, read and written without root.

``ImageBoot`` finds the partition in the image's MBR partition table and goes
through mtools at that byte offset (``mcopy -i IMAGE@@OFFSET``): no loop
device, no mount, no root. ``DirBoot`` is a boot partition that is already
mounted (``/media/$USER/bootfs``). Both refuse a partition that is not a
Raspberry Pi boot partition (no ``config.txt`` and ``cmdline.txt``).
"""

from __future__ import annotations

import os
import shutil
import struct
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

SECTOR_BYTES = 512
FAT_TYPES = {0x06: "FAT16", 0x0B: "FAT32 (CHS)", 0x0C: "FAT32 (LBA)", 0x0E: "FAT16 (LBA)"}
PI_BOOT_MARKERS = ("config.txt", "cmdline.txt")
_COMPRESSED = {b"\xfd7zXZ\x00": "xz (unxz it first)", b"PK\x03\x04": "zip (unzip it first)",
               b"\x1f\x8b": "gzip (gunzip it first)", b"(\xb5/\xfd": "zstd (unzstd it first)"}


class FlashError(ValueError):
    """The image, the boot partition or an input cannot be used; the message says why."""


@dataclass(frozen=True)
class Partition:
    index: int  # 1-based, as in /dev/mmcblk0p1
    type_id: int
    start_lba: int
    sectors: int

    @property
    def offset_bytes(self) -> int:
        return self.start_lba * SECTOR_BYTES


def read_mbr(image: Path) -> list[Partition]:
    """The primary partitions of an MBR-partitioned image (a GPT or compressed image is refused)."""
    try:
        with image.open("rb") as fh:
            head = fh.read(SECTOR_BYTES)
    except OSError as exc:
        raise FlashError(f"{image}: cannot read: {exc}") from None
    for magic, what in _COMPRESSED.items():
        if head.startswith(magic):
            raise FlashError(f"{image}: this is a compressed image ({what})")
    if len(head) < SECTOR_BYTES or head[510:512] != b"\x55\xaa":
        raise FlashError(f"{image}: no MBR partition table (not a disk image?)")
    parts = []
    for i in range(4):
        entry = head[446 + 16 * i: 446 + 16 * (i + 1)]
        type_id = entry[4]
        start, sectors = struct.unpack_from("<II", entry, 8)
        if type_id == 0xEE:
            raise FlashError(f"{image}: GPT-partitioned; Raspberry Pi OS images use an MBR table")
        if type_id and sectors:
            parts.append(Partition(i + 1, type_id, start, sectors))
    return parts


def _check_fat(image: Path, part: Partition) -> None:
    size = image.stat().st_size
    if part.offset_bytes + part.sectors * SECTOR_BYTES > size:
        raise FlashError(f"{image}: partition {part.index} runs past the end of the image (truncated file?)")
    with image.open("rb") as fh:
        fh.seek(part.offset_bytes)
        boot = fh.read(SECTOR_BYTES)
    if boot[510:512] != b"\x55\xaa" or not (boot[54:59] == b"FAT16" or boot[54:59] == b"FAT12"
                                             or boot[82:87] == b"FAT32"):
        raise FlashError(f"{image}: partition {part.index} is typed FAT but holds no FAT file system")


def _mtools() -> None:
    missing = [t for t in ("mcopy", "mdir", "mmd") if shutil.which(t) is None]
    if missing:
        raise FlashError(f"{', '.join(missing)} not found: install mtools (apt install mtools)")


class BootPartition:
    """Files at the root of (or in folders on) a boot partition, by '/'-separated name."""

    description = "boot partition"

    def names(self) -> set[str]:
        raise NotImplementedError

    def read(self, name: str) -> bytes | None:
        raise NotImplementedError

    def write(self, name: str, data: bytes) -> None:
        raise NotImplementedError

    def copy_in(self, source: Path, name: str) -> None:
        self.write(name, source.read_bytes())

    def check_raspberry_pi(self) -> None:
        have = {n.lower() for n in self.names()}
        missing = [m for m in PI_BOOT_MARKERS if m not in have]
        if missing:
            raise FlashError(f"{self.description} is not a Raspberry Pi boot partition "
                             f"(no {' or '.join(missing)})")


class DirBoot(BootPartition):
    def __init__(self, root: Path) -> None:
        if not root.is_dir():
            raise FlashError(f"--boot-dir {root}: not a directory")
        self.root = root
        self.description = f"--boot-dir {root}"

    def names(self) -> set[str]:
        return {p.name for p in self.root.iterdir()}

    def read(self, name: str) -> bytes | None:
        path = self.root / name
        return path.read_bytes() if path.is_file() else None

    def write(self, name: str, data: bytes) -> None:
        path = self.root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)


class ImageBoot(BootPartition):
    """The first FAT partition of a disk image, through mtools at its byte offset."""

    def __init__(self, image: Path) -> None:
        _mtools()
        if image.is_block_device():
            raise FlashError(f"--image {image} is a device: give an image file, or mount the card's boot "
                             "partition and use --boot-dir")
        if not image.is_file():
            raise FlashError(f"--image {image}: no such file")
        if not os.access(image, os.W_OK):
            raise FlashError(f"--image {image}: not writable")
        fats = [p for p in read_mbr(image) if p.type_id in FAT_TYPES]
        if not fats:
            raise FlashError(f"{image}: no FAT partition in the partition table, so no Raspberry Pi "
                             "boot partition")
        self.partition = fats[0]
        _check_fat(image, self.partition)
        self.image = image
        self.description = (f"{image} partition {self.partition.index} "
                            f"(offset {self.partition.offset_bytes} B)")
        self._made_dirs: set[str] = set()

    @property
    def _target(self) -> str:
        return f"{self.image}@@{self.partition.offset_bytes}"

    def _run(self, *argv: str) -> subprocess.CompletedProcess[bytes]:
        env = dict(os.environ, MTOOLS_SKIP_CHECK="1", MTOOLS_NO_VFAT="0")
        proc = subprocess.run(argv, capture_output=True, env=env, timeout=120)
        return proc

    def names(self) -> set[str]:
        proc = self._run("mdir", "-b", "-i", self._target, "::/")
        if proc.returncode != 0:
            err = proc.stderr.decode(errors="replace").strip()
            raise FlashError(f"{self.description}: mdir failed: {err}")
        return {line.rstrip("/").rsplit("/", 1)[-1] for line in proc.stdout.decode(errors="replace").split()}

    def read(self, name: str) -> bytes | None:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "file"
            proc = self._run("mcopy", "-n", "-i", self._target, f"::/{name}", str(out))
            if proc.returncode != 0 or not out.exists():
                return None
            return out.read_bytes()

    def _mkdirs(self, name: str) -> None:
        parts = name.split("/")[:-1]
        for i in range(1, len(parts) + 1):
            folder = "/".join(parts[:i])
            if folder in self._made_dirs:
                continue
            self._run("mmd", "-D", "s", "-i", self._target, f"::/{folder}")  # exists already: fine
            self._made_dirs.add(folder)

    def write(self, name: str, data: bytes) -> None:
        self._mkdirs(name)
        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp) / Path(name).name
            src.write_bytes(data)
            proc = self._run("mcopy", "-o", "-n", "-i", self._target, str(src), f"::/{name}")
        if proc.returncode != 0:
            raise FlashError(f"{self.description}: writing {name} failed: "
                             f"{proc.stderr.decode(errors='replace').strip()} (partition full?)")


def open_boot(image: Path | None, boot_dir: Path | None) -> BootPartition:
    if (image is None) == (boot_dir is None):
        raise FlashError("give exactly one of --image FILE or --boot-dir DIR")
    boot: BootPartition = ImageBoot(image) if image is not None else DirBoot(boot_dir)  # type: ignore[arg-type]
    boot.check_raspberry_pi()
    return boot
