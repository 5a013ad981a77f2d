"""The paper's experiment and the suites beyond it: the grid (`grid`), running it (`runner`),
the cell records (`records`) and the tables built from them (`tables`).
"""
