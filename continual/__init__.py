"""Continual learning with PaCo (appendix A.3.1): ``paco extend``.

A trained parameter set Φ (K groups) spans a subspace of policies. A new task is first looked
for inside it: a new compositional vector w_new, with Φ frozen. If no w reaches the success
threshold, Φ grows by new groups that only the new task uses, so the old tasks keep their
policies bit for bit.
"""
