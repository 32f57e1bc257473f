<!--
  Cart-pole of PILCO (Deisenroth & Rasmussen 2011; MATLAB scenarios/cartPole).

  World axes: x is the rail (PILCO's cart position x), z is up (gravity along -z), y is unused
  (the motion is planar in the x-z plane). The pole hinge turns about -y, so that
  theta = 0 hangs the pole straight down, theta = pi holds it upright and positive theta swings
  the tip towards +x: the site "tip" lies at (x + l sin(theta), 0, -l cos(theta)).

  Physics chosen to reproduce PILCO's ODE exactly:
  * explicit inertia (<inertial>); geoms are massless and visual only (inertiafromgeom="false");
    the pole is a uniform rod: mass m at l/2, inertia m l^2/12 about its centre;
  * contacts off, RK4 at timestep 0.01 s (one tenth of the 0.1 s control period);
  * viscous cart friction as slider damping b;
  * control = horizontal force on the cart (motor, gear 1), clipped to [-10, 10] N.

  Parameters: cart mass 0.5 kg, pole mass 0.5 kg, pole length l = 0.5 m, b = 0.1 N/(m/s),
  g = 9.82 m/s^2.
  Geometry for a 3D replay: geom "cart_box" (box half-sizes), geom "pole_rod" (capsule from the
  hinge to the tip, radius size[0], half-length size[1]), geom "rail", site "tip".
-->
<mujoco model="cartpole">
  <compiler angle="radian" inertiafromgeom="false"/>

  <option timestep="0.01" integrator="RK4" gravity="0 0 -9.82">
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
      <body name="pole" pos="0 0 0">
        <joint name="pole_hinge" type="hinge" axis="0 -1 0" damping="0"/>
        <!-- uniform rod: m l^2 / 12 = 0.5 * 0.5^2 / 12 about the centre, at l / 2 below the hinge -->
        <inertial pos="0 0 -0.25" mass="0.5"
                  diaginertia="0.010416666666666666 0.010416666666666666 1e-06"/>
        <geom name="pole_rod" type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02"
              rgba="0.8 0.3 0.2 1"/>
        <site name="tip" pos="0 0 -0.5" size="0.03" rgba="1 0.8 0 1"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="force" joint="cart_slider" gear="1" ctrllimited="true" ctrlrange="-10 10"/>
  </actuator>
</mujoco>
