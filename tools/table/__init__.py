"""The switching-coordinate table (moved to a package; see tools/table/generation.py)."""
from .generation import *  # noqa: F401,F403
from .generation import (__all__, COMPENSATED_WINDOW, DEFICIT_RESOLUTION, FALSIFY_PER_CELL, CylinderParams,  # noqa: F401
                         _coordinates_for, _cylinder_data, _grid_keys, _lower_cells, _running, _strokes, table_rows)
