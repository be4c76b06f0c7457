"""Analyses of trained runs: ``pose`` (Fig. 7: does φ encode the robot's pose?). The run reports
(Table 1, Fig. 4, the learning curves) are ``sfjax.report``."""
