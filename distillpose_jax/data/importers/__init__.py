"""Capture formats -> the 7-Scenes layout: TUM RGB-D sequences, nerfstudio ``transforms.json``, COLMAP models.

Each importer writes ``OUT/seq-01`` (training frames) and ``OUT/seq-02`` (test frames, every ``test_every``-th
frame in capture order), ``TrainSplit.txt`` / ``TestSplit.txt``, ``intrinsics.json``, and per frame
``frame-XXXXXX.color.png`` (or ``.color.jpg``: a JPEG or PNG source is copied as it is),
``frame-XXXXXX.depth.png`` (uint16 millimetres, 65535 = no depth) where the source has depth,
``frame-XXXXXX.pose.txt`` (4x4 camera-to-world, metres, OpenCV axes), and ``frame-XXXXXX.intrinsics.json`` for
a frame whose camera is not the scene's (the most common one, in ``intrinsics.json``). It returns a report of
what it converted, the convention change it applied and every frame it skipped with the reason.

* TUM RGB-D (``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` with ``timestamp tx ty tz qx qy qz qw``; depth
  PNGs at 5000 per metre): colour, depth and ground truth are associated by timestamp as the benchmark's
  ``associate.py`` does (candidate pairs within ``max_difference`` seconds, matched greedily by smallest
  difference, each entry used once). TUM's ground truth is already camera-to-world with OpenCV camera axes;
  only the quaternion order changes (x y z w -> w x y z).
* nerfstudio: ``transforms.json`` with camera-to-world matrices in OpenGL axes (x right, y up, z backwards)
  -> OpenCV (x right, y down, z forward): ``c2w_cv = c2w_gl @ diag(1, -1, -1, 1)``. Intrinsics ``fl_x fl_y cx cy
  w h`` (global or per frame), or instant-ngp's ``camera_angle_x`` alone. Depth (``depth_file_path``) is read as uint16 in
  ``depth_unit_scale_factor`` metres per unit (nerfstudio's default 1e-3).
* COLMAP: a sparse model (``cameras``, ``images``, ``points3D``, ``.txt`` or ``.bin``; read with pycolmap) and
  its image folder. COLMAP stores world-to-camera poses (``QW QX QY QZ TX TY TZ``); they are inverted, and
  multiplied by ``scale`` (metres per model unit: an SfM model's scale is arbitrary unless it was
  georegistered). COLMAP's pixel centres are at +0.5 (its principal point is measured from the image corner),
  so ``cx, cy`` lose 0.5. Distortion models are undistorted with OpenCV (any number of cameras). There is no depth; each frame gets a sparse depth map instead, the
  camera-frame depth of every 3D point the image observes at the pixel where it observes it, and
  ``intrinsics.json`` says ``"depth": "sparse"``. Frustum overlaps for mining are then the fraction of image
  a's observed points that project inside image b (the depth formula evaluated at those points only), which
  is what a dense depth map gives at its sampled pixels, restricted to textured, triangulated places: it ignores
  walls without features and counts a point that is occluded in b as visible.

One module per format (``tum``, ``nerfstudio``, ``colmap``), each with its ``import_*`` function, its command-line
``ARGUMENTS`` and ``options``; ``scene`` is what they share (the scene writer, the undistortion maps).
"""

from distillpose_jax.data.importers import colmap, nerfstudio, tum
from distillpose_jax.data.importers.colmap import COLMAP_DISTORTED, COLMAP_PINHOLE, default_colmap_images, import_colmap  # noqa: F401
from distillpose_jax.data.importers.nerfstudio import OPENGL_TO_OPENCV, import_nerfstudio  # noqa: F401
from distillpose_jax.data.importers.scene import Undistorter, auto_test_every, decodable, write_scene  # noqa: F401
from distillpose_jax.data.importers.tum import TUM_DEFAULT_INTRINSICS, associate, import_tum  # noqa: F401

# --from NAME -> the format's module (its ARGUMENTS and options), and its importer
FORMATS = {"tum": tum, "nerfstudio": nerfstudio, "colmap": colmap}
IMPORTERS = {"tum": import_tum, "nerfstudio": import_nerfstudio, "colmap": import_colmap}
