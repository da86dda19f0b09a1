"""spotcli: sub-pixel centroiding of point-like spots.

Pixel convention (used everywhere in this package): coordinates are 0-based,
pixel ``i`` covers ``[i - 0.5, i + 0.5]`` so pixel centres sit on integers, and
``x`` is the column index, ``y`` the row index of a ``(row, col)`` numpy array.

Importing this package is cheap: heavy modules (astropy, OpenCV, numba) load
only inside the functions that need them.
"""

__version__ = "0.1.0"
