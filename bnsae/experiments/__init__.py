"""Experiments: library functions returning pandas DataFrames for the paper's
tables and figures (notebooks only call and plot them).

* :mod:`.recognition`: Table I, Table III, Fig. 8;
* :mod:`.bn_mask`: Fig. 3, Fig. 7, the mask-threshold explorer;
* :mod:`.detection`: detection accuracy, Tables II and IV, Figs. 5, 6, 9;
* :mod:`.calibration`: the synthetic twin's statistics against the real sample (docs/twin.md).
"""
