<!--
  Cart-double-pendulum of PILCO (MATLAB scenarios/cartDoublePendulum, dynamics_cdp.m;
  Deisenroth 2010, Appendix C): two uniform rods on a hinge at a cart, a horizontal force on
  the cart.

  World axes: x is the rail (PILCO's cart position x), z is up (gravity along -z), y is unused
  (planar motion in the x-z plane). Both hinges turn about -y. PILCO's state holds the links'
  ABSOLUTE angles theta1 = q_hinge1, theta2 = q_hinge1 + q_hinge2 (MuJoCo's hinges are
  relative); theta = 0 hangs a link straight down, theta = pi holds it upright, positive
  theta swings it towards +x: the site "tip" lies at
  (x + l1 sin theta1 + l2 sin theta2, 0, -l1 cos theta1 - l2 cos theta2).
  (The reference's angles are ours minus pi; its tip is x - l sin of its angles.)

  Physics chosen to reproduce dynamics_cdp.m exactly:
  * explicit inertia (<inertial>); geoms are massless and visual only (inertiafromgeom="false");
    each link is a uniform rod: mass m at l/2, inertia m l^2/12 about its centre;
  * contacts off, RK4 at timestep 0.005 s (one tenth of the 0.05 s control period);
  * viscous cart friction as slider damping b; no friction at the hinges;
  * control = horizontal force on the cart (motor, gear 1), clipped to [-20, 20] N.

  Parameters: cart 0.5 kg, links 0.5 kg / 0.6 m each, b = 0.1 N/(m/s), g = 9.82 m/s^2.
  Geometry for a 3D replay: geom "cart_box", geom "rail", geoms "link1_rod", "link2_rod"
  (capsules), site "tip".
-->
<mujoco model="cart_double_pendulum">
  <compiler angle="radian" inertiafromgeom="false"/>

  <option timestep="0.005" integrator="RK4" gravity="0 0 -9.82">
    <flag contact="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" mass="0"/>
  </default>

  <worldbody>
    <geom name="rail" type="capsule" fromto="-3 0 0 3 0 0" size="0.01" rgba="0.5 0.5 0.5 1"/>
    <body name="cart" pos="0 0 0">
      <joint name="cart_slider" type="slide" axis="1 0 0" damping="0.1"/>
      <inertial pos="0 0 0" mass="0.5" diaginertia="0.001 0.001 0.001"/>
      <geom name="cart_box" type="box" size="0.1 0.05 0.05" rgba="0.2 0.4 0.8 1"/>
      <body name="link1" pos="0 0 0">
        <joint name="hinge1" type="hinge" axis="0 -1 0" damping="0"/>
        <!-- uniform rod: m l^2 / 12 = 0.5 * 0.6^2 / 12 about the centre, at l / 2 below the hinge -->
        <inertial pos="0 0 -0.3" mass="0.5" diaginertia="0.015 0.015 1e-06"/>
        <geom name="link1_rod" type="capsule" fromto="0 0 0 0 0 -0.6" size="0.02"
              rgba="0.8 0.3 0.2 1"/>
        <body name="link2" pos="0 0 -0.6">
          <joint name="hinge2" type="hinge" axis="0 -1 0" damping="0"/>
          <inertial pos="0 0 -0.3" mass="0.5" diaginertia="0.015 0.015 1e-06"/>
          <geom name="link2_rod" type="capsule" fromto="0 0 0 0 0 -0.6" size="0.02"
                rgba="0.2 0.6 0.3 1"/>
          <site name="tip" pos="0 0 -0.6" size="0.03" rgba="1 0.8 0 1"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="force" joint="cart_slider" gear="1" ctrllimited="true" ctrlrange="-20 20"/>
  </actuator>
</mujoco>
