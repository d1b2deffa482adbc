"""Grids of ``paco train`` runs over seeds and variants, on Ray or serially: the grid and its
recipes (`grid`), the sweep folder and the loop that runs its trials (`driver`), the runners
(`runner`) and one trial's process (`trial`). The command is `paco.commands.sweep`.
"""
