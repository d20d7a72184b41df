"""The learned parts (``gencorres.models``): the implicit VAE of stage I (``implicit``) and
its SALD training samples (``sampling``), the induced-correspondence regularizers r_geo and
r_cyc (``regularizers``), marching cubes with simplification (``meshing``), and the mesh
generator of stage III with its r_d regularizer (``mesh_generator``)."""
