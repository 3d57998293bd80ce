"""FlyingRobot-v0, the paper's flying robot (Section V), in one package:

* :mod:`~cegil_gym.flying_robot.dynamics`: the equations of motion and their RK4 period, in
  NumPy, CasADi and JAX;
* :mod:`~cegil_gym.flying_robot.env`: the plant (:data:`~cegil_gym.flying_robot.env.PLANT`,
  X0) and the Gymnasium env; :mod:`~cegil_gym.flying_robot.vector`: its vectorised twin;
  :mod:`~cegil_gym.flying_robot.rendering`: the pygame drawing;
* :mod:`~cegil_gym.flying_robot.expert`: the NMPC expert;
* :mod:`~cegil_gym.flying_robot.requirement`: the paper's PSTL requirement;
* :mod:`~cegil_gym.flying_robot.problem`: the trainer's settings, the substep of
  ``trainers.verify`` and the :class:`~cegil_gym.problems.Problem` factory.
"""
