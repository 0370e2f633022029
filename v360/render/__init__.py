"""The renderer, behind a small contract: `stage` (the pipeline stage), `params`, `worker` (the
Blender subprocess and its typed job / result protocol), `cryptomatte` (pure maths, no Blender) and
`scene` (the only module that imports bpy, inside the worker process only)."""
