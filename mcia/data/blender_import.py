"""Open a ``scene.glb`` in Blender at its own frame rate, with the clip seams as timeline markers.

    python -m mcia.data.blender_import out/scene/scene.glb            # starts Blender with the scene
    python -m mcia.data.blender_import out/scene/scene.glb --save scene.blend   # headless, saves a .blend
    blender --python mcia/data/blender_import.py -- out/scene/scene.glb          # the same, from Blender

Blender's glTF importer turns seconds into frames at the scene's current rate (24 fps in a new
file) and sets no frame range; this script sets the rate from the file's ``fps`` (30) first,
imports, sets the frame range to the scene's frames and puts a marker at the first frame of
every clip naming its pairs (``clip 3: 0+5 1+2 ...``). The script runs inside Blender's own
Python, so it reads the file with the standard library only and imports nothing of ``mcia``.
"""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys


def glb_json(path: str) -> dict:
    """The JSON chunk of a GLB file (the standard library only: this runs inside Blender)."""
    with open(path, "rb") as f:
        head = f.read(20)
        if len(head) < 20 or struct.unpack_from("<I", head, 0)[0] != 0x46546C67:
            raise ValueError(f"{path}: not a glTF binary (.glb) file")
        length = struct.unpack_from("<I", head, 12)[0]
        return json.loads(f.read(length))


def clip_markers(extras: dict) -> list[tuple[int, str]]:
    """``(frame, label)`` at the first frame of each clip: its pairs as ``a+b`` (real indices)."""
    partners, per_clip = extras.get("partners"), extras.get("frames_per_clip")
    if not partners or not per_clip:
        return []
    markers = []
    for k, table in enumerate(partners):
        pairs = [f"{a}+{b}" for a, b in enumerate(table) if b > a]
        singles = [f"{a}" for a, b in enumerate(table) if b < 0]
        markers.append((k * per_clip, f"clip {k}: " + " ".join(pairs + singles)))
    return markers


def import_scene(path: str) -> dict:
    """Inside Blender: set the rate, import ``path``, set the frame range and markers. -> extras."""
    import bpy

    extras = glb_json(path).get("scenes", [{}])[0].get("extras", {})
    scene = bpy.context.scene
    fps = float(extras.get("fps", 30))
    scene.render.fps, scene.render.fps_base = max(1, round(fps)), round(fps) / fps if fps >= 1 else 1.0
    bpy.ops.import_scene.gltf(filepath=path)
    if "frames" in extras:
        scene.frame_start, scene.frame_end = 0, int(extras["frames"]) - 1
        scene.frame_set(0)
    for frame, label in clip_markers(extras):
        scene.timeline_markers.new(label, frame=frame)
    return extras


def _blender_main(argv: list[str]) -> None:
    args = argv[argv.index("--") + 1:] if "--" in argv else []
    if not args:
        raise SystemExit("usage: blender --python blender_import.py -- SCENE.glb [--save FILE.blend]")
    import_scene(args[0])
    if "--save" in args:
        import bpy

        bpy.ops.wm.save_as_mainfile(filepath=args[args.index("--save") + 1])


def main(argv: list[str] | None = None) -> int:
    """Outside Blender: start it on this script (headless when ``--save`` is given)."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0].startswith("-"):
        print("usage: python -m mcia.data.blender_import SCENE.glb [--save FILE.blend]", file=sys.stderr)
        return 2
    glb_json(argv[0])  # a clear error before Blender starts
    blender = shutil.which("blender")
    if blender is None:
        print("blender not found on PATH (Debian/Ubuntu: apt-get install blender; or blender.org)", file=sys.stderr)
        return 1
    headless = ["-b"] if "--save" in argv else []
    return subprocess.call([blender, *headless, "--python", __file__, "--", *argv])


if __name__ == "__main__":
    try:
        import bpy  # noqa: F401  (inside Blender)
    except ImportError:
        sys.exit(main())
    else:
        _blender_main(sys.argv)
