"""The paper's experiments and their figures, built on the library (`prioqp_jax`).

    hexagon            Section 4, Fig. 2: six robots, a hexagon formation and three goal
                       tasks under three priority stacks (`prioqp hexagon`)
    compare            the hexagon under the K-matrix, lexicographic and weighted schemes
    montecarlo         Proposition 1 over random teams (`prioqp montecarlo`)
    learning_problems  the paper's three learning problems (costs, samplers, networks)
    training           `prioqp train`: fitted value iteration for them, with evaluations
    double_integrator  Appendix A, Fig. 3: LQR vs min-norm CLF controller vs RL policy
    lqr                the Riccati oracle of Appendix A
    figures            the matplotlib figures of these experiments

Nothing in the library imports this package; the command line (`prioqp_jax.cli`) does.
"""
