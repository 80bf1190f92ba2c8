"""The paper's studies over the pumps: the Table 1 validation case (``table1``), single pump
runs with the paper's drive (``runs``) and the end-to-end reproduction of Table 2 and Figures
5, 7 and 9 (``reproduce``)."""

from .reproduce import WIDTHS, peristaltic_case, reproduce
from .runs import run_gear, run_peristaltic
from .table1 import PAPER_DNS, PAPER_FCM, POSITIONS, RESOLUTIONS, run_table1, table1_mesh

__all__ = ["PAPER_DNS", "PAPER_FCM", "POSITIONS", "RESOLUTIONS", "WIDTHS", "peristaltic_case",
           "reproduce", "run_gear", "run_peristaltic", "run_table1", "table1_mesh"]
