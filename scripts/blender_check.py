"""Open kama's animated GLB and BVH in Blender and print what Blender makes of them.

    blender -b --python scripts/blender_check.py -- animation.glb animation.bvh [--json out.json]

Imports the GLB with Blender's glTF importer (File > Import > glTF 2.0) and the BVH with its
motion-capture importer (File > Import > Motion Capture (.bvh)), both with their default axis
conversion (Y up in the files -> Blender's Z up), the scene at the BVH's frame rate. Prints per
file the bone count and frame range; the mesh's height at the first frame (extent of the skinned,
evaluated mesh along Blender's up axis, Z), its lowest and highest point; the BVH armature's
height (extent of its posed bone heads and tails along Z); and, bone by bone, how far the BVH's
posed joints lie from the glTF armature's at the first and the last frame (both files hold the
same skeleton; the GLB animates the scale per frame, the BVH keeps the first frame's bone
lengths). Runs inside Blender (bpy); not part of the kama package.
"""

import json
import sys

import bpy
from mathutils import Vector

try:  # Debian 12's Blender 3.4 glTF importer still says np.bool, which its numpy 1.24 removed
    import numpy

    if not hasattr(numpy, "bool"):
        numpy.bool = bool
except ImportError:  # the glTF importer needs numpy in Blender's Python (Debian: python3-numpy)
    pass


def _patch_bvh_reader():
    """Blender 3.4's BVH importer opens files with mode 'rU', which Python 3.11 (Debian 12's
    Blender runs on it) no longer accepts; give that module an open() that drops the 'U'."""
    import builtins

    from io_anim_bvh import import_bvh

    def open_(file, mode="r", *args, **kwargs):
        return builtins.open(file, mode.replace("U", ""), *args, **kwargs)

    import_bvh.open = open_


def _args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    out = None
    if "--json" in argv:
        i = argv.index("--json")
        out = argv[i + 1]
        argv = argv[:i] + argv[i + 2:]
    if len(argv) != 2:
        raise SystemExit("usage: blender -b --python scripts/blender_check.py -- "
                         "animation.glb animation.bvh [--json out.json]")
    return argv[0], argv[1], out


def _bvh_fps(path):
    with open(path) as f:
        for line in f:
            if line.strip().lower().startswith("frame time:"):
                return 1.0 / float(line.split(":", 1)[1])
    raise SystemExit(f"{path}: no Frame Time line")


def _new_objects(before):
    return [o for o in bpy.data.objects if o.name not in before]


def _frame_range(arm):
    action = arm.animation_data.action if arm.animation_data and arm.animation_data.action else None
    return [float(x) for x in action.frame_range] if action else None


def _mesh_extent(obj):
    dg = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    mesh = ev.to_mesh()
    try:
        zs = [(ev.matrix_world @ v.co).z for v in mesh.vertices]
        return len(mesh.vertices), min(zs), max(zs)
    finally:
        ev.to_mesh_clear()


def _bone_points(arm):
    """World positions of the posed bones' heads by name, and all heads and tails."""
    M = arm.matrix_world
    heads = {pb.name: M @ pb.head for pb in arm.pose.bones}
    points = list(heads.values()) + [M @ pb.tail for pb in arm.pose.bones]
    return heads, points


def main():
    glb, bvh, out = _args()
    fps = _bvh_fps(bvh)
    scene = bpy.context.scene
    # an empty scene at the motion's frame rate (the glTF importer turns seconds into frames with it)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps = round(fps)
    scene.render.fps_base = round(fps) / fps

    before = {o.name for o in bpy.data.objects}
    bpy.ops.import_scene.gltf(filepath=glb)
    gl_objs = _new_objects(before)
    gl_arm = next(o for o in gl_objs if o.type == "ARMATURE")
    gl_mesh = next(o for o in gl_objs if o.type == "MESH")

    before = {o.name for o in bpy.data.objects}
    _patch_bvh_reader()
    bpy.ops.import_anim.bvh(filepath=bvh, frame_start=1, use_fps_scale=False, update_scene_fps=False,
                            update_scene_duration=False)
    bvh_arm = next(o for o in _new_objects(before) if o.type == "ARMATURE")

    gl_range, bvh_range = _frame_range(gl_arm), _frame_range(bvh_arm)
    report = {"blender": bpy.app.version_string, "fps": fps,
              "glb": {"file": glb, "bones": len(gl_arm.data.bones), "frame_range": gl_range},
              "bvh": {"file": bvh, "bones": len(bvh_arm.data.bones), "frame_range": bvh_range}}

    def at(gl_frame, bvh_frame):
        scene.frame_set(int(round(gl_frame)))
        n, zmin, zmax = _mesh_extent(gl_mesh)
        gl_heads, _ = _bone_points(gl_arm)
        scene.frame_set(int(round(bvh_frame)))
        heads, points = _bone_points(bvh_arm)
        zs = [p.z for p in points]
        common = [k for k in heads if k in gl_heads]
        d = [(heads[k] - gl_heads[k]).length for k in common]
        top = max(heads, key=lambda k: heads[k].z)
        bottom = min(heads, key=lambda k: heads[k].z)
        # the subject's left: left-minus-right of the hips and shoulders (anny's and SMPL's names),
        # facing = left x up
        pairs = [(a, b) for a, b in (("upperleg01.L", "upperleg01.R"), ("shoulder01.L", "shoulder01.R"),
                                      ("left_hip", "right_hip"), ("left_shoulder", "right_shoulder"))
                 if a in heads and b in heads]
        facing = None
        if pairs:
            left = sum((heads[a] - heads[b] for a, b in pairs), Vector((0, 0, 0)))
            f = left.cross(Vector((0, 0, 1)))
            facing = list(f.normalized()) if f.length > 1e-9 else None
        return {"gl_frame": gl_frame, "bvh_frame": bvh_frame,
                "mesh_vertices": n, "mesh_height_m": zmax - zmin, "mesh_z": [zmin, zmax],
                "bvh_armature_height_m": max(zs) - min(zs), "bvh_z": [min(zs), max(zs)],
                "bvh_highest_joint": top, "bvh_lowest_joint": bottom, "bvh_facing": facing,
                "joints_compared": len(common),
                "bvh_vs_glb_joint_mm": {"mean": 1000 * sum(d) / len(d), "max": 1000 * max(d)}}

    g0, b0 = (gl_range or [1, 1])[0], (bvh_range or [1, 1])[0]
    report["first_frame"] = at(g0, b0)
    if gl_range and bvh_range:
        report["last_frame"] = at(gl_range[1], bvh_range[1])

    for name in ("glb", "bvh"):
        r = report[name]
        print(f"{name}: {r['bones']} bones, frames {r['frame_range']}")
    for key in ("first_frame", "last_frame"):
        if key in report:
            r = report[key]
            print(f"{key} (glTF frame {r['gl_frame']:g}, BVH frame {r['bvh_frame']:g}): mesh height "
                  f"{r['mesh_height_m']:.3f} m (z {r['mesh_z'][0]:.3f} .. {r['mesh_z'][1]:.3f}), BVH armature height "
                  f"{r['bvh_armature_height_m']:.3f} m (z {r['bvh_z'][0]:.3f} .. {r['bvh_z'][1]:.3f}); "
                  f"BVH joints vs glTF joints over {r['joints_compared']} bones: mean "
                  f"{r['bvh_vs_glb_joint_mm']['mean']:.2f} mm, max {r['bvh_vs_glb_joint_mm']['max']:.2f} mm")
            facing = "?" if r["bvh_facing"] is None else "(" + ", ".join(f"{c:+.2f}" for c in r["bvh_facing"]) + ")"
            print(f"upright ({key}): highest joint {r['bvh_highest_joint']}, lowest {r['bvh_lowest_joint']}, "
                  f"the subject faces {facing} (Blender axes; the camera at the origin looks along +Y)")
    print(f"Blender {report['blender']}")
    if out:
        with open(out, "w") as f:
            json.dump(report, f, indent=1)


main()
