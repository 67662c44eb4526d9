"""The geometric path: a query's camera by PnP against a database's 3-D points, with no learned part and no JAX.

``features`` (ORB keypoints and their matches), ``vocabulary`` (the bag of words), ``triangulation`` (points from
known poses where a frame has no depth), ``index`` (the database side, ``GeometryIndex`` and ``build_geometry``),
``settings`` (``PnPSettings``) and ``solve`` (retrieval, PnP, matches by projection: ``solve_query``). It runs on
OpenCV, numpy and pycolmap, so the ONNX Runtime deployment (``deploy.onnx_localize``) and a database without a
model (``inference.database.build_database(None, ...)``) use it where JAX is not needed.
"""
