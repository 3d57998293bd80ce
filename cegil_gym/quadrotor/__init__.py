"""QuadRotor-v0, ARCH-COMP AINNCS's quadrotor ("QUAD"), in one package:

* :mod:`~cegil_gym.quadrotor.dynamics`: the benchmark's 12 equations of motion and their RK4
  period, in NumPy, CasADi and JAX;
* :mod:`~cegil_gym.quadrotor.env`: the plant (:data:`~cegil_gym.quadrotor.env.PLANT`, X0,
  the input bounds measured on the published network) and the Gymnasium env;
  :mod:`~cegil_gym.quadrotor.vector`: its vectorised twin;
* :mod:`~cegil_gym.quadrotor.expert`: the NMPC expert;
* :mod:`~cegil_gym.quadrotor.requirement`: the benchmark's reach property as PSTL;
* :mod:`~cegil_gym.quadrotor.peers`: the benchmark's published network (``data/``);
* :mod:`~cegil_gym.quadrotor.problem`: the trainer's settings, the substep and published X0
  of ``trainers.verify`` and the :class:`~cegil_gym.problems.Problem` factory.
"""
