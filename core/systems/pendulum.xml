<!--
  Pendulum of PILCO (MATLAB scenarios/pendulum): a uniform rod on a fixed pivot, driven by a
  torque at the pivot.

  World axes: x is horizontal, z is up (gravity along -z), y is unused (planar motion in the
  x-z plane). The hinge turns about -y, so that theta = 0 hangs the rod straight down,
  theta = pi holds it upright and positive theta swings the tip towards +x: the site "tip"
  lies at (l sin(theta), 0, -l cos(theta)).

  Physics chosen to reproduce PILCO's ODE (m l^2/3) theta'' = u - b theta' - m g (l/2) sin(theta):
  * explicit inertia (<inertial>); geoms are massless and visual only (inertiafromgeom="false");
    uniform rod: mass m at l/2, inertia m l^2/12 about its centre (m l^2/3 about the pivot);
  * contacts off, RK4 at timestep 0.01 s (one tenth of the 0.1 s control period);
  * viscous friction as hinge damping b;
  * control = torque at the pivot (motor, gear 1), clipped to [-2.5, 2.5] N m.

  Parameters: m = 1 kg, l = 1 m, b = 0.01 N m/(rad/s), g = 9.82 m/s^2.
  Geometry for a 3D replay: geom "pivot" (sphere), geom "pole_rod" (capsule from the pivot to
  the tip, radius size[0], half-length size[1]), site "tip".
-->
<mujoco model="pendulum">
  <compiler angle="radian" inertiafromgeom="false"/>

  <option timestep="0.01" integrator="RK4" gravity="0 0 -9.82">
    <flag contact="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" mass="0"/>
  </default>

  <worldbody>
    <geom name="pivot" type="sphere" pos="0 0 0" size="0.04" rgba="0.5 0.5 0.5 1"/>
    <body name="pole" pos="0 0 0">
      <joint name="pole_hinge" type="hinge" axis="0 -1 0" damping="0.01"/>
      <!-- uniform rod: m l^2 / 12 = 1 * 1^2 / 12 about the centre, at l / 2 below the pivot -->
      <inertial pos="0 0 -0.5" mass="1"
                diaginertia="0.08333333333333333 0.08333333333333333 1e-06"/>
      <geom name="pole_rod" type="capsule" fromto="0 0 0 0 0 -1" size="0.02"
            rgba="0.8 0.3 0.2 1"/>
      <site name="tip" pos="0 0 -1" size="0.04" rgba="1 0.8 0 1"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="torque" joint="pole_hinge" gear="1" ctrllimited="true" ctrlrange="-2.5 2.5"/>
  </actuator>
</mujoco>
