"""Convert a legacy (non-zip) PyTorch ``.pth`` state dict to safetensors, without torch.

The legacy format (torch < 1.6, ``_use_new_zipfile_serialization=False``) is a sequence of
pickles followed by raw bytes:

1. the magic number ``0x1950A86A20F9469CFC6C``, 2. the protocol version (1001), 3. a dict of
system info (endianness, type sizes), 4. the pickled object itself, in which each tensor is
``torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks)`` and each
storage a persistent id ``("storage", StorageType, key, location, numel, view_metadata)``,
5. the pickled list of storage keys, then 6. for each key in that order, an int64 element
count followed by the storage's raw little-endian data.

Usage: ``convert_pth.py IN.pth OUT.safetensors [--list]``. Only numpy is needed; safetensors is
written by hand (8-byte little-endian header length, JSON header, raw data).
"""

from __future__ import annotations

import collections
import json
import pickle
import struct
import sys
from pathlib import Path

import numpy as np

MAGIC = 0x1950A86A20F9469CFC6C
PROTOCOL = 1001

# torch storage class name -> (numpy dtype, safetensors dtype)
STORAGE_TYPES = {
    "FloatStorage": (np.float32, "F32"),
    "DoubleStorage": (np.float64, "F64"),
    "HalfStorage": (np.float16, "F16"),
    "LongStorage": (np.int64, "I64"),
    "IntStorage": (np.int32, "I32"),
    "ShortStorage": (np.int16, "I16"),
    "CharStorage": (np.int8, "I8"),
    "ByteStorage": (np.uint8, "U8"),
    "BoolStorage": (np.bool_, "BOOL"),
}


class StorageType:
    """Stands for ``torch.FloatStorage`` and friends inside the pickle."""

    def __init__(self, name: str):
        if name not in STORAGE_TYPES:
            raise ValueError(f"unsupported storage type torch.{name}")
        self.name = name
        self.dtype = STORAGE_TYPES[name][0]


class Storage:
    """A storage whose bytes are read after the object pickle."""

    def __init__(self, kind: StorageType, key: str, numel: int):
        self.kind = kind
        self.key = key
        self.numel = numel
        self.data: np.ndarray | None = None


class LazyTensor:
    """The arguments of ``_rebuild_tensor_v2``; materialised once storages are read."""

    def __init__(self, storage: Storage, offset: int, size, stride):
        self.storage = storage
        self.offset = int(offset)
        self.size = tuple(int(s) for s in size)
        self.stride = tuple(int(s) for s in stride)

    def materialise(self) -> np.ndarray:
        data = self.storage.data
        if data is None:
            raise ValueError(f"storage {self.storage.key} was never read")
        item = data.itemsize
        view = np.lib.stride_tricks.as_strided(
            data[self.offset :],
            shape=self.size,
            strides=tuple(s * item for s in self.stride),
        )
        return np.ascontiguousarray(view)


def _rebuild_tensor_v2(
    storage, offset, size, stride, requires_grad=False, hooks=None, *rest
):
    return LazyTensor(storage, offset, size, stride)


def _rebuild_parameter(data, requires_grad=False, hooks=None, *rest):
    return data


class Unpickler(pickle.Unpickler):
    def __init__(self, f, storages: dict[str, Storage]):
        super().__init__(f)
        self.storages = storages

    def find_class(self, module, name):
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild_tensor_v2
        if module == "torch._utils" and name == "_rebuild_parameter":
            return _rebuild_parameter
        if module == "torch" and name.endswith("Storage"):
            return StorageType(name)
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and pid and pid[0] == "storage"):
            raise pickle.UnpicklingError(f"unknown persistent id {pid!r}")
        _, kind, key, _location, numel, view = pid
        if view is not None:
            raise pickle.UnpicklingError(
                f"storage views are not supported (storage {key})"
            )
        if key not in self.storages:
            self.storages[key] = Storage(kind, key, int(numel))
        return self.storages[key]


def load_legacy(path: Path) -> dict[str, np.ndarray]:
    with open(path, "rb") as f:
        if f.read(2) == b"PK":
            raise ValueError(f"{path}: a zip-format checkpoint, not the legacy format")
        f.seek(0)
        magic = pickle.load(f)
        if magic != MAGIC:
            raise ValueError(f"{path}: bad magic number {magic!r}")
        protocol = pickle.load(f)
        if protocol != PROTOCOL:
            raise ValueError(f"{path}: unsupported protocol version {protocol}")
        info = pickle.load(f)
        if not info.get("little_endian", False):
            raise ValueError(f"{path}: big-endian checkpoints are not supported")
        storages: dict[str, Storage] = {}
        obj = Unpickler(f, storages).load()
        keys = pickle.load(f)
        for key in keys:
            (numel,) = struct.unpack("<q", f.read(8))
            st = storages[key]
            if numel != st.numel:
                raise ValueError(
                    f"{path}: storage {key} has {numel} elements, expected {st.numel}"
                )
            nbytes = numel * np.dtype(st.kind.dtype).itemsize
            buf = f.read(nbytes)
            if len(buf) != nbytes:
                raise ValueError(f"{path}: truncated storage {key}")
            st.data = np.frombuffer(buf, dtype=st.kind.dtype)
    if "state_dict" in obj and isinstance(obj["state_dict"], dict):
        obj = obj["state_dict"]
    out = {}
    for name, value in obj.items():
        if isinstance(value, LazyTensor):
            out[name] = value.materialise()
    return out


def write_safetensors(tensors: dict[str, np.ndarray], path: Path) -> None:
    header: dict[str, object] = {
        "__metadata__": {"format": "pt", "source": "convert_pth.py"}
    }
    offset = 0
    blobs = []
    for name in sorted(tensors):
        arr = tensors[name]
        st_dtype = next(
            v[1] for v in STORAGE_TYPES.values() if np.dtype(v[0]) == arr.dtype
        )
        raw = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()
        header[name] = {
            "dtype": st_dtype,
            "shape": list(arr.shape),
            "data_offsets": [offset, offset + len(raw)],
        }
        offset += len(raw)
        blobs.append(raw)
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * (-len(head) % 8)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(head)))
        f.write(head)
        for raw in blobs:
            f.write(raw)
    tmp.replace(path)


def main(argv: list[str]) -> int:
    args = [a for a in argv if not a.startswith("--")]
    if len(args) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    src, dst = Path(args[0]), Path(args[1])
    tensors = load_legacy(src)
    if "--list" in argv:
        for name, arr in tensors.items():
            print(f"{name}\t{arr.dtype}\t{list(arr.shape)}")
    dst.parent.mkdir(parents=True, exist_ok=True)
    write_safetensors(tensors, dst)
    n = sum(a.size for a in tensors.values())
    print(f"wrote {dst}: {len(tensors)} tensors, {n} values", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
