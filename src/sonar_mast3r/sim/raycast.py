"""First-hit ray casting over triangle meshes (spec section 8).

:class:`RayCaster` wraps Embree through ``embreex``'s direct API (one scene, one geometry per
mesh) and falls back to ``trimesh``'s pure-Python intersector where embreex is not installed.
Hits carry the ray length, the geometry (mesh) index and the triangle index; normals are looked
up from the meshes' face normals so both backends return the same thing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

#: Rays per embree call; bounds the temporary buffers without slowing the cast.
_CHUNK = 1 << 18


@dataclass(eq=False)
class Hits:
    """First hits of N rays.

    ``t`` (N,) float32 ray length in metres (``inf`` = miss); ``geom`` (N,) int32 mesh index
    (-1 = miss); ``prim`` (N,) int32 triangle index within that mesh (-1 = miss).
    """

    t: np.ndarray
    geom: np.ndarray
    prim: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.geom >= 0


class RayCaster:
    """Casts rays against a fixed list of meshes; geometry index = position in ``meshes``."""

    def __init__(self, meshes: list[trimesh.Trimesh], backend: str = "auto") -> None:
        self.meshes = list(meshes)
        normals = [np.asarray(m.face_normals, dtype=np.float32) for m in self.meshes]
        self._normals = normals
        self._offsets = np.cumsum([0] + [len(n) for n in normals])
        self._all_normals = np.concatenate(normals) if normals else np.zeros((0, 3), np.float32)
        self.backend = self._pick(backend)
        if self.backend == "embree":
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh

            self._scene = rtcore_scene.EmbreeScene()
            for m in self.meshes:
                TriangleMesh(self._scene, np.ascontiguousarray(m.triangles, dtype=np.float32))
        else:
            self._tm = trimesh.util.concatenate(self.meshes) if self.meshes else None
            self._face_geom = np.repeat(
                np.arange(len(self.meshes), dtype=np.int32), [len(m.faces) for m in self.meshes]
            )

    @staticmethod
    def _pick(backend: str) -> str:
        if backend not in ("auto", "embree", "trimesh"):
            raise ValueError(f"unknown ray-casting backend {backend!r}")
        if backend in ("auto", "embree"):
            try:
                import embreex  # noqa: F401

                return "embree"
            except ImportError:
                if backend == "embree":
                    raise
        return "trimesh"

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """First hits of rays ``origins`` (N, 3) or (3,) along unit ``directions`` (N, 3)."""
        d = np.ascontiguousarray(directions.reshape(-1, 3), dtype=np.float32)
        o = np.broadcast_to(np.asarray(origins, dtype=np.float32), d.shape)
        o = np.ascontiguousarray(o)
        n = len(d)
        t = np.full(n, np.inf, np.float32)
        geom = np.full(n, -1, np.int32)
        prim = np.full(n, -1, np.int32)
        if n == 0 or not self.meshes:
            return Hits(t, geom, prim)
        if self.backend == "embree":
            for s in range(0, n, _CHUNK):
                e = min(n, s + _CHUNK)
                res = self._scene.run(o[s:e], d[s:e], output=1)
                g = res["geomID"].astype(np.int32)
                ok = g >= 0
                geom[s:e] = g
                prim[s:e] = np.where(ok, res["primID"], -1)
                t[s:e] = np.where(ok, res["tfar"], np.inf)
        else:
            loc, ray_idx, tri_idx = self._tm.ray.intersects_location(o, d, multiple_hits=False)
            if len(ray_idx):
                dist = np.linalg.norm(loc - o[ray_idx], axis=1).astype(np.float32)
                t[ray_idx] = dist
                g = self._face_geom[tri_idx]
                geom[ray_idx] = g
                prim[ray_idx] = tri_idx - self._offsets[g]
        return Hits(t, geom, prim)

    def normals(self, hits: Hits) -> np.ndarray:
        """Unit face normals (N, 3) float32 of the hit triangles (zeros for misses)."""
        out = np.zeros((len(hits.t), 3), np.float32)
        ok = hits.hit
        if ok.any():
            idx = self._offsets[hits.geom[ok]] + hits.prim[ok]
            out[ok] = self._all_normals[idx]
        return out
