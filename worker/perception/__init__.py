"""CrowdGrasp perception library: pure functions over point clouds.

Modules, each small and free of web or database code:

- :mod:`.cloud` — the :class:`Cloud` value type and validation
- :mod:`.io` — PCD (ascii / binary / binary_compressed) and PLY reading and writing
- :mod:`.preprocess` — outlier removal, voxel downsampling, normals, FPFH features
- :mod:`.registration` — FPFH + RANSAC/FGR global registration and coloured ICP; upright (yaw + translation) registration
- :mod:`.metrics` — the seven merge metrics of Kent et al. (ICRA 2014), eqs. 1–7
- :mod:`.classifier` — the entropy decision-tree merge classifier
- :mod:`.builder` — Algorithm 1, graph-based model construction
- :mod:`.descriptor` — a global descriptor for the recognition shortlist
- :mod:`.recognition` — recognition by ``s_err``, with grasps in the query frame
- :mod:`.grasps` — grasp poses and their statistics
- :mod:`.grasp_planning` — a recognition's grasps made ready to execute against the query and its support plane
- :mod:`.segmentation` — tabletop plane removal and Euclidean clustering
- :mod:`.store` — serialising object models
"""

from .errors import CloudError, ModelError, PerceptionError

__all__ = ["CloudError", "ModelError", "PerceptionError"]
