"""Static assets of the dashboard (meshes, styles). The URDFs of the built-in arms live in
robots/urdf/."""
