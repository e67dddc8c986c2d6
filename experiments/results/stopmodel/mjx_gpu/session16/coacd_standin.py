"""Stand-in for coacd 1.0.14 on the nbpe GPU machine (session 16): the real package's 13 MB
library did not fit the device call's 64 MiB. run_coacd returns the decompositions that the
real coacd 1.0.14 (seed 0) gave on the CPU machine for the same input (vertices, faces and
arguments, by SHA-256), stored in precomputed.npz; any other input raises RuntimeError, which
nbpe.objects logs and answers with the convex hull (look for 'convex decomposition failed')."""
import hashlib
import os
import sys

import numpy as np

__version__ = "1.0.14+precomputed"
_DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "precomputed.npz")


class Mesh:
    def __init__(self, vertices=None, indices=None):
        self.vertices = np.ascontiguousarray(np.zeros((0, 3)) if vertices is None else vertices,
                                             dtype=np.double)
        self.indices = np.ascontiguousarray(np.zeros((0, 3)) if indices is None else indices,
                                            dtype=np.int32)


def _key(v, f, kw):
    h = hashlib.sha256(np.ascontiguousarray(v, np.float64).tobytes())
    h.update(np.ascontiguousarray(f, np.int32).tobytes())
    h.update(repr(sorted(kw.items())).encode())
    return h.hexdigest()


def run_coacd(mesh, **kw):
    k = _key(mesh.vertices, mesh.indices, kw)
    with np.load(_DATA) as z:
        if k + "__n" not in z:
            print(f"coacd stand-in: no precomputed decomposition for {k}", file=sys.stderr)
            raise RuntimeError(f"coacd stand-in: no precomputed decomposition for {k}")
        n = int(z[k + "__n"])
        out = [[z[f"{k}__{i}__v"].copy(), z[f"{k}__{i}__f"].copy()] for i in range(n)]
    print(f"coacd stand-in: precomputed decomposition {k[:12]} ({n} parts)", file=sys.stderr)
    return out


def set_log_level(level):
    pass
