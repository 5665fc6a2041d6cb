"""Assembly graphs (ROS-free): the tree type and its validation (tree), parsing VLM replies (parse), the
IKEA-Manual metrics (metrics), baselines (baselines, shape), the two-stage manual planner and its backends
(planner), Set-of-Marks labelling (set_of_marks), drawings (graph_png) and item data (data).

Heavy modules (planner with openai, set_of_marks with OpenCV, graph_png with matplotlib) are imported only where
they are used; this package namespace re-exports the light core.
"""
from .metrics import ItemScore, Summary, score_item, summarise
from .parse import ParseError, PartEntry, parse_part_list, parse_tree, parse_tree_text
from .tree import AssemblyGraph, Step, TreeError, canonical, tree_from_steps, validate, validation_errors

__all__ = ["AssemblyGraph", "Step", "TreeError", "ParseError", "PartEntry", "ItemScore", "Summary", "canonical",
           "validate", "validation_errors", "tree_from_steps", "parse_tree", "parse_tree_text", "parse_part_list",
           "score_item", "summarise"]
