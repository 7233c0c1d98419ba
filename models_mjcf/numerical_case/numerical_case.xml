<!--
  Numerical case of the paper, section 4, Fig. 4 and Table 1: the physical
  side of the lumped-mass system (actuation system + experimental component).

  Units: SI throughout (m, kg, s, N, N/m, N*s/m). Stroke along world x.

  Source of every value: Table 1 of the paper.
    m_ACT = 0.1 kg      actuator mass          -> body "actuator", geom mass
    d_ACT = 1 N*s/m     actuator damping       -> joint "stroke" damping (absolute velocity)
    k_ACT = 100 N/m     actuator stiffness     -> position actuator "actuator" kp
    m_EXP = 0.02 kg     experimental mass      -> body "load_cell" child, geom mass
    d_EXP = 0.05 N*s/m  experimental damping   -> tendon "exp_spring" damping
    k_EXP = 1000 N/m    experimental stiffness -> tendon "exp_spring" stiffness

  Reading of "the actuator and its controller are modelled as a second-order
  response with equivalent mechanical properties" (../shared/NOTES.md):
  m_ACT is tied to the commanded position u through k_ACT, damped by d_ACT
  against the ground, so  m_ACT x'' = k_ACT (u - x) - d_ACT x' - lambda.
  The experimental mass is rigidly joined to the actuator through the load
  cell, so both share the joint "stroke" and
  lambda = m_EXP x'' + d_EXP x' + k_EXP x.

  The experimental spring-damper is a spatial tendon from a ground anchor to
  a site on the experimental body, so its force acts on that body and the
  force sensor on the welded child sees it: the sensor reads the force that
  the actuator exerts on the experimental component, lambda = f_b^EXP.
  Tendon length at x = 0 equals its springlength (anchor 1 m away): the
  spring is relaxed at the initial position.

  Natural frequency of the actuator with the experimental component attached
  (u fixed): sqrt((k_ACT + k_EXP) / (m_ACT + m_EXP)) = sqrt(1100 / 0.12)
  = 95.74 rad/s = 15.24 Hz.

  Physics step 1e-4 s = the paper's 10 kHz; implicitfast integrates the
  joint and tendon damping implicitly. Gravity is off: the stroke is
  horizontal and nothing here depends on it.

  Contacts and constraints are off (<flag>): the lumped system has neither
  (no contact, joint or tendon limit, friction loss or equality), so the
  step skips the collision and constraint stages, 2.7 -> 2.1 us per step on
  the project's VM with the same trajectory (tests/test_models.py holds the
  model to stepping as with the flags on). A limit or a contact added here
  needs them back on.
-->
<mujoco model="numerical_case">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="1e-4" integrator="implicitfast" gravity="0 0 0">
    <flag contact="disable" constraint="disable"/>
  </option>

  <worldbody>
    <site name="exp_anchor" pos="-1 0 0" size="0.005"/>
    <body name="actuator" pos="0 0 0">
      <joint name="stroke" type="slide" axis="1 0 0" damping="1"/>
      <geom name="actuator_mass" type="box" size="0.01 0.01 0.01" mass="0.1" rgba="0.9 0.5 0.1 1"/>
      <body name="load_cell" pos="0.02 0 0">
        <site name="load_cell" pos="0 0 0" size="0.004"/>
        <site name="interface" pos="0 0 0" size="0.003"/>
        <geom name="exp_mass" type="box" size="0.005 0.01 0.01" mass="0.02" rgba="0.2 0.7 0.3 1"/>
        <site name="exp_attach" pos="0 0 0" size="0.003"/>
      </body>
    </body>
  </worldbody>

  <tendon>
    <!-- length at x = 0 is 1.02 m (anchor at -1, attachment at +0.02) -->
    <spatial name="exp_spring" stiffness="1000" damping="0.05" springlength="1.02">
      <site site="exp_anchor"/>
      <site site="exp_attach"/>
    </spatial>
  </tendon>

  <actuator>
    <position name="actuator" joint="stroke" kp="100"/>
  </actuator>

  <sensor>
    <force name="load_cell" site="load_cell"/>
    <jointpos name="encoder" joint="stroke"/>
    <jointvel name="rod_velocity" joint="stroke"/>
  </sensor>
</mujoco>
