"""Structure from motion: cameras for a folder of photographs, with pycolmap (COLMAP's library).

- :mod:`mvs.sfm.photos`: which files of a folder are photos, their sizes and EXIF focal lengths
  (no pycolmap needed, so the client can check a folder before uploading it).
- :mod:`mvs.sfm.options`: the settings of one run.
- :mod:`mvs.sfm.reconstruct`: features, matching, incremental mapping and undistortion to a
  pinhole camera, with progress; the result says what registered and what did not.
- :mod:`mvs.sfm.diagnosis`: turns an incomplete result into warnings or an :class:`~mvs.errors.SfmError`
  naming the photos to add or drop.
- :mod:`mvs.sfm.alignment`: similarity alignment of recovered cameras to reference ones, and
  per-view rotation and centre errors (for tests and the benchmark against laser-registered cameras).

pycolmap is an optional dependency (``pip install nr2[sfm]``); :mod:`mvs.sfm.reconstruct` imports
it when it runs and says how to install it when it is missing.
"""
