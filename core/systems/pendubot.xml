<!--
  Pendubot of PILCO (MATLAB scenarios/pendubot, dynamics_pendubot.m; Deisenroth 2010,
  Appendix C): the double pendulum of double_pendulum.xml with a torque at the shoulder only
  (the elbow is passive).

  World axes: x is horizontal, z is up (gravity along -z), y is unused (planar motion in the
  x-z plane). Both hinges turn about -y. PILCO's state holds the links' ABSOLUTE angles
  theta1 = q_shoulder, theta2 = q_shoulder + q_elbow (MuJoCo's hinges are relative);
  theta = 0 hangs a link straight down, theta = pi holds it upright, positive theta swings it
  towards +x: the site "tip" lies at (l1 sin theta1 + l2 sin theta2, 0,
  -l1 cos theta1 - l2 cos theta2). (The reference's angles are ours minus pi.)

  Physics chosen to reproduce dynamics_pendubot.m exactly:
  * explicit inertia (<inertial>); geoms are massless and visual only (inertiafromgeom="false");
    each link is a uniform rod: mass m at l/2, inertia m l^2/12 about its centre;
  * contacts off, RK4 at timestep 0.005 s (one tenth of the 0.05 s control period);
  * no friction (b1 = b2 = 0);
  * control = torque at the shoulder (motor "torque", gear 1), clipped to [-3.5, 3.5] N m.

  Parameters: m1 = m2 = 0.5 kg, l1 = l2 = 0.5 m, g = 9.82 m/s^2.
  Geometry for a 3D replay: geom "pivot", geoms "link1_rod", "link2_rod" (capsules), site "tip".
-->
<mujoco model="pendubot">
  <compiler angle="radian" inertiafromgeom="false"/>

  <option timestep="0.005" integrator="RK4" gravity="0 0 -9.82">
    <flag contact="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" mass="0"/>
  </default>

  <worldbody>
    <geom name="pivot" type="sphere" pos="0 0 0" size="0.04" rgba="0.5 0.5 0.5 1"/>
    <body name="link1" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 -1 0" damping="0"/>
      <!-- uniform rod: m l^2 / 12 = 0.5 * 0.5^2 / 12 about the centre, at l / 2 below the hinge -->
      <inertial pos="0 0 -0.25" mass="0.5"
                diaginertia="0.010416666666666666 0.010416666666666666 1e-06"/>
      <geom name="link1_rod" type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02"
            rgba="0.8 0.3 0.2 1"/>
      <body name="link2" pos="0 0 -0.5">
        <joint name="elbow" type="hinge" axis="0 -1 0" damping="0"/>
        <inertial pos="0 0 -0.25" mass="0.5"
                  diaginertia="0.010416666666666666 0.010416666666666666 1e-06"/>
        <geom name="link2_rod" type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02"
              rgba="0.2 0.6 0.3 1"/>
        <site name="tip" pos="0 0 -0.5" size="0.03" rgba="1 0.8 0 1"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="torque" joint="shoulder" gear="1" ctrllimited="true" ctrlrange="-3.5 3.5"/>
  </actuator>
</mujoco>
