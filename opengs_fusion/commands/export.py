"""``opengs-fusion export MAP --what {splats,mesh,objects} --out PATH [--object ID]``.

MAP is the folder written by ``opengs-fusion map --out`` or the checkpoint file inside it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from opengs_fusion.commands.common import load_map
from opengs_fusion.edit.history import EditHistory
from opengs_fusion.edit.registry import ObjectRegistry
from opengs_fusion.io.checkpoint import Checkpoint
from opengs_fusion.io.mesh import export_mesh
from opengs_fusion.io.objects_json import write_objects_json
from opengs_fusion.io.ply import write_object_ply, write_splats_ply


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map", help="the folder written by `opengs-fusion map --out`, or its map.ckpt")
    parser.add_argument("--what", required=True, choices=("splats", "mesh", "objects"),
                        help="splats: 3DGS PLY; mesh: TSDF mesh (PLY/OBJ/GLB/STL by extension); objects: JSON boxes")
    parser.add_argument("--out", required=True, help="output file")
    parser.add_argument("--object", type=int, default=None, metavar="ID",
                        help="splats only: export just this object's Gaussians (its id in the map's object list)")
    parser.add_argument("--weight-threshold", type=float, default=1.0,
                        help="mesh only: minimum TSDF weight of a voxel used by marching cubes (default 1)")


def registry_of(ckpt: Checkpoint) -> ObjectRegistry:
    """The checkpoint's objects as a registry (empty when none were saved)."""
    objs = ckpt.objects
    if isinstance(objs, ObjectRegistry):
        return objs
    return ObjectRegistry(objs or [])


def history_of(ckpt: Checkpoint) -> EditHistory:
    """The checkpoint's edit history (empty when none was saved)."""
    return ckpt.history if isinstance(ckpt.history, EditHistory) else EditHistory()


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.object is not None and args.what != "splats":
        raise ValueError("--object only applies to --what splats")
    path, ckpt = load_map(args.map)
    hmap = ckpt.hmap
    out.parent.mkdir(parents=True, exist_ok=True)  # as map --out creates its folder
    if args.what == "splats":
        g = hmap.snapshot(semantics=False, keyframes=False).gaussians
        if args.object is not None:
            reg = registry_of(ckpt)
            if args.object not in reg:
                known = ", ".join(str(o.id) for o in reg) or "none"
                raise ValueError(f"no object {args.object} in {path} (object ids: {known})")
            n = write_object_ply(out, g, reg.get(args.object).gaussian_ids)
        else:
            if len(g) == 0:
                raise ValueError(f"{path} has no Gaussians to export")
            n = write_splats_ply(out, g)
        print(f"wrote {n} Gaussians to {out}")
    elif args.what == "mesh":
        nv, nt = export_mesh(out, hmap, args.weight_threshold)
        print(f"wrote mesh with {nv} vertices and {nt} triangles to {out}")
    else:
        reg = registry_of(ckpt)
        n = write_objects_json(out, list(reg), metadata={"map": str(path), "voxel_size": hmap.voxel_size,
                                                         "map_version": hmap.version})
        print(f"wrote {n} objects to {out}")
    return 0
