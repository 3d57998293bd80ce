"""AdaptiveCruise-v0, ARCH-COMP AINNCS's adaptive cruise control, in one package:

* :mod:`~cegil_gym.adaptive_cruise.dynamics`: the benchmark's equations of motion and their
  RK4 period, in NumPy, CasADi and JAX;
* :mod:`~cegil_gym.adaptive_cruise.env`: the plant
  (:data:`~cegil_gym.adaptive_cruise.env.PLANT`, the training and published X0) and the
  Gymnasium env; :mod:`~cegil_gym.adaptive_cruise.vector`: its vectorised twin;
* :mod:`~cegil_gym.adaptive_cruise.expert`: the NMPC expert;
* :mod:`~cegil_gym.adaptive_cruise.requirement`: the benchmark's safety property as PSTL;
* :mod:`~cegil_gym.adaptive_cruise.peers`: the benchmark's published networks (``data/``) as
  policies;
* :mod:`~cegil_gym.adaptive_cruise.problem`: the trainer's settings, the substep and
  published X0 of ``trainers.verify`` and the :class:`~cegil_gym.problems.Problem` factory.
"""
