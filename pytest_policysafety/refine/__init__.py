"""Counterexample-guided refinement (Algorithm 2 of Gangopadhyay & Dasgupta, NeurIPS 2021).

Parts: ``network`` (a policy as a trainable torch module, saved back in its input format),
``replay`` (reaching a recorded state again), ``subpolicy`` (training pi_c from the states before
the saddle points), ``correction`` (the PPO-clip update of pi_old towards pi_c), ``distance``
(the variation distance of equation 6), ``algorithm`` (one refinement: pi_c, its corrected
rollouts, the correction), ``evidence`` (what a candidate is judged on: known failures replayed,
nominal reward, D_v), ``rounds`` (rounds until pi_new passes on evidence) and ``session``
(``pytest --refine``).
"""
