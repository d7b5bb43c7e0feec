<!--
  Course (yaw) dynamics of the ELFIN E200 AUV, eq. (66) of the SADP paper with its Table 1 constants:

      psi_dot = r
      (I_zz - N_rdot) r_dot = N_r u_x r + N_r|r| r|r| + N_delta u_x^2 delta_r + N_omega omega

  Mapping onto MuJoCo (every physical constant of the plant lives in this file):
    I_zz = 11.61                inertia of the hull about z (the x, y entries only satisfy the triangle rule)
    -N_rdot = 53.87             hydrodynamic added mass, as joint armature
    -N_r u_x = 13.66 (u_x = 1)  linear damping       } polynomial joint damping (MuJoCo >= 4):
    -N_r|r| = 10.37             quadratic damping    } torque = -13.66 r - 10.37 r|r|
    N_delta u_x^2 = 7.103       rudder moment per rad, actuator gear; rudder limited to +-0.79 rad (45 deg)
    N_omega = 4.58              disturbance moment per unit omega, actuator gear, unbounded
  The surge speed u_x = 1 m/s enters only through the damping and rudder gains above.
  Semi-implicit Euler with a 0.005 s step (40 substeps per 0.2 s control period): the one-control-step map
  matches the ODE within 1e-4 rad (the error is about dt/2 times the change of r, at most 9e-5 in the box),
  at half the cost of RK4 with a 0.01 s step (which matches to 1e-11 but misses the 5 s collection target).
-->
<mujoco model="auv_yaw">
  <compiler angle="radian"/>
  <option timestep="0.005" integrator="Euler" gravity="0 0 0">
    <flag contact="disable" constraint="disable" equality="disable" frictionloss="disable" limit="disable"
          gravity="disable" warmstart="disable" filterparent="disable" midphase="disable" island="disable"
          spring="disable" sensor="disable"/>
  </option>
  <custom>
    <!-- control period of the course controller, in seconds (the paper's Delta_t) -->
    <numeric name="control_period" data="0.2"/>
    <!-- surge speed u_x in m/s, already folded into the gains below; kept for readers and tools -->
    <numeric name="surge_speed" data="1.0"/>
  </custom>
  <worldbody>
    <body name="hull">
      <inertial pos="0 0 0" mass="488.84" diaginertia="5.805 5.805 11.61"/>
      <joint name="yaw" type="hinge" axis="0 0 1" armature="53.87" damping="13.66 10.37"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="rudder" joint="yaw" gear="7.103" ctrllimited="true" ctrlrange="-0.79 0.79"/>
    <motor name="disturbance" joint="yaw" gear="4.58" ctrllimited="false"/>
  </actuator>
</mujoco>
