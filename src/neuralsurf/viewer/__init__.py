"""A live web viewer for runs (``neuralsurf view``) and training (``neuralsurf fit --viewer``).

Built on viser: the training cameras as frustums with thumbnails, the bounding sphere, a coarse
mesh, and a render from the browser's own camera, all in the capture's world coordinates.
``geometry`` and ``gate`` are plain numpy/threading and import without viser; ``app`` and
``training`` need it (``pip install 'neuralsurf[viewer]'``).
"""
