"""Synthetic ScanNet-layout benchmark generator (``scenecl generate``).

Modules, in data-flow order:

- :mod:`.rooms` — procedural furnished rooms (shell, door, windows, furniture groups).
- :mod:`.shapes` — mesh primitives with face ids.
- :mod:`.styles` — material families, source/target palettes, lighting, the domain shift.
- :mod:`.textures` — solid 3D textures (albedo as a function of the world point).
- :mod:`.camera` — intrinsics and handheld trajectories.
- :mod:`.render` — Open3D ray casting, shadow map and vectorised shading.
- :mod:`.sensor` — colour camera (exposure, white balance, blur, noise) and depth sensor.
- :mod:`.pose_error`, :mod:`.label_filt` — realism factors (off by default): the recorded poses'
  error, unlabelled pixels in the written labels.
- :mod:`.writer` — atomic ScanNet-layout output; :mod:`.categories` — raw ids and the tsv.
- :mod:`.generate` — orchestration, ``generate_dataset``, ``generate_scene``;
  :mod:`.preview` — ``preview.png``.

"""
