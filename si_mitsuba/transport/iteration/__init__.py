"""The iteration ``L_m = Le + T*_m L_{m-1}`` and its mean (docs/design.md
sections 5.7-5.8): a kernel beside pure functions.

``stochastic.py``  ``StochasticIteration``: the accumulators (the mean, the
                   direct part), float64 sums, state
``start.py``       ``L_0``: the ambient start from escape fractions
``burn_in.py``     the auto burn-in's rule (pure functions of a scalar series)
"""
