"""`ConstantData`: a frozen dataclass of numpy constants (a collision model, a net's weights) that
is static jit config: hashed and compared by its content, so two loads of one file are equal (no
recompile) and different data is never mistaken for the same."""

from __future__ import annotations

import dataclasses
import hashlib

import jax
import numpy as np


class ConstantData:
    """Mixin for a `@dataclasses.dataclass(frozen=True, eq=False)` whose fields are numpy arrays and
    plain values: __eq__ / __hash__ by a SHA-256 digest of every field (computed once)."""

    def content_digest(self) -> str:
        digest = self.__dict__.get("_digest")
        if digest is None:
            sha = hashlib.sha256()
            for field in dataclasses.fields(self):
                for leaf in jax.tree.leaves(getattr(self, field.name)):
                    array = np.asarray(leaf)
                    sha.update(f"{field.name}:{array.dtype}:{array.shape}:".encode())
                    sha.update(np.ascontiguousarray(array).tobytes())
            digest = sha.hexdigest()
            object.__setattr__(self, "_digest", digest)
        return digest

    def __eq__(self, other) -> bool:
        return type(other) is type(self) and other.content_digest() == self.content_digest()

    def __hash__(self) -> int:
        return hash(self.content_digest())
