"""Importers: turn calibrated photo sets from other tools into MVSNet scene folders.

One module per source format reads its files into :class:`~mvs.importers.calibrated_image.CalibratedImage`
values and whatever geometry it knows (sparse points, a bounding box):

- :mod:`mvs.importers.colmap`: COLMAP sparse models, text and binary (undistorted images).
- :mod:`mvs.importers.projection_sets`: one projection matrix per image, e.g. Middlebury ``*_par.txt``.
- :mod:`mvs.importers.strecha`: Strecha-style ``*.camera`` files.
- :mod:`mvs.importers.sevenscenes`: Microsoft 7-Scenes RGB-D frames, with their sensor depth as ground truth.

Then :mod:`mvs.importers.scene_writer` derives depth ranges (:mod:`mvs.importers.depth_range`) and the
pair list (:func:`mvs.view_selection.pair_scores`, on stand-in points from
:mod:`mvs.importers.proxy_points` when there are no sparse points) and writes the scene;
:mod:`mvs.importers.montage` draws the geometry through the written cameras, to check them.
"""
