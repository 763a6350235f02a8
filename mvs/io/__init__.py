"""Readers and writers of the MVSNet layout: PFM depth maps, camera files, pair lists, images."""
