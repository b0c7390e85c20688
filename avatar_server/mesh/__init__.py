"""The avatar's body as a mesh: segment shapes sized from the skeleton (pure numpy:
:mod:`.shapes`, :mod:`.torso`, :mod:`.body`) and their glTF export (:mod:`.gltf`,
trimesh; imported only by the I/O layers)."""
