"""The mapping core shared by robot logs and the simulator: occupancy and
coverage grids, ray casting, frontiers, candidate viewpoints and the state image."""

from opere_rl.mapping.frontiers import CandidateOptions, FrontierPieces, candidate_viewpoints, frontier_mask, frontier_pieces
from opere_rl.mapping.grid import LogOddsModel, OccupancyGrid, visible_cells
from opere_rl.mapping.raycast import RayCells, traverse
from opere_rl.mapping.state import MAP_COLOURS, ExplorationMapper, MappingOptions, map_classes, map_image

__all__ = [
    "CandidateOptions",
    "ExplorationMapper",
    "LogOddsModel",
    "MAP_COLOURS",
    "MappingOptions",
    "OccupancyGrid",
    "RayCells",
    "candidate_viewpoints",
    "frontier_mask",
    "frontier_pieces",
    "FrontierPieces",
    "map_classes",
    "map_image",
    "traverse",
    "visible_cells",
]
