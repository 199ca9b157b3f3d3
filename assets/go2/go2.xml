<mujoco model="go2">
  <!--
  Unitree Go2 from primitive geoms (boxes, capsules, spheres; no meshes).
  Kinematics, link masses and inertias (principal-axis form), joint axes and ranges, collision
  sizes and the imu site follow MuJoCo Menagerie unitree_go2/go2.xml; its cylinders become capsules
  or spheres of the same radius (the two shin cylinders one capsule) and its meshes are not used.
  Torque limits follow the unitree_rl_gym training URDF (hip 23.7, thigh 23.7, calf 35.55 N*m),
  the limits its PD clips to and the ones in its MuJoCo deploy model (Menagerie has calf 45.43).
  Joint and actuator order: FL, FR, RL, RR x (hip, thigh, calf), the same as qpos. Joint damping
  0.01 (unitree_ros), armature 0.01 (Menagerie), no joint friction (as in unitree_rl_gym training).
  Legs collide only with the world, never with each other (self-collisions off, as in legged_gym).
  The `home` keyframe is the unitree_rl_gym default joint pose with the feet on the floor.
  -->
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="go2">
      <geom contype="1" conaffinity="0" condim="3" friction="0.6" margin="0.001"
            rgba="0.25 0.25 0.28 1"/>
      <joint damping="0.01" armature="0.01"/>
      <site group="5"/>
      <default class="abduction">
        <joint axis="1 0 0" range="-1.0472 1.0472"/>
        <motor ctrlrange="-23.7 23.7"/>
      </default>
      <default class="front_hip">
        <joint axis="0 1 0" range="-1.5708 3.4907"/>
        <motor ctrlrange="-23.7 23.7"/>
      </default>
      <default class="back_hip">
        <joint axis="0 1 0" range="-0.5236 4.5379"/>
        <motor ctrlrange="-23.7 23.7"/>
      </default>
      <default class="knee">
        <joint axis="0 1 0" range="-2.7227 -0.83776"/>
        <motor ctrlrange="-35.55 35.55"/>
      </default>
      <default class="hip_visual">
        <geom contype="0" conaffinity="0" rgba="0.6 0.6 0.62 1"/>
      </default>
      <default class="foot">
        <geom type="sphere" size="0.022" friction="0.8 0.02 0.01"
              rgba="0.1 0.1 0.1 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base" pos="0 0 0.445" childclass="go2">
      <inertial pos="0.021112 0 -0.005366" quat="-0.000543471 0.713435 -0.00173769 0.700719"
                mass="6.921" diaginertia="0.107027 0.0980771 0.0244531"/>
      <freejoint/>
      <geom name="trunk" type="box" size="0.1881 0.04675 0.057" rgba="0.8 0.8 0.82 1"/>
      <geom name="head_upper" type="sphere" size="0.05" pos="0.285 0 0.01"/>
      <geom name="head_lower" type="sphere" size="0.047" pos="0.293 0 -0.06"/>
      <site name="imu" pos="-0.02557 0 0.04232"/>

      <body name="FL_hip" pos="0.1934 0.0465 0">
        <inertial pos="-0.0054 0.00194 -0.000105" quat="0.497014 0.499245 0.505462 0.498237"
                  mass="0.678" diaginertia="0.00088403 0.000596003 0.000479967"/>
        <joint name="FL_hip_joint" class="abduction"/>
        <geom class="hip_visual" type="capsule" size="0.046" fromto="0 0.07 0 0 0.09 0"/>
        <body name="FL_thigh" pos="0 0.0955 0">
          <inertial pos="-0.00374 -0.0223 -0.0327" quat="0.829533 0.0847635 -0.0200632 0.551623"
                    mass="1.152" diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="FL_thigh_joint" class="front_hip"/>
          <geom name="FL_thigh" type="box" size="0.017 0.01225 0.1065" pos="0 0 -0.1065"/>
          <body name="FL_calf" pos="0 0 -0.213">
            <inertial pos="0.00629595 -0.000622121 -0.141417" quat="0.710672 0.00154099 -0.00450087 0.703508"
                      mass="0.241352" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="FL_calf_joint" class="knee"/>
            <geom name="FL_calf" type="capsule" size="0.013" fromto="-0.002 0 -0.001 0.018 0 -0.185"/>
            <geom name="FL_foot" class="foot" pos="-0.002 0 -0.213"/>
            <site name="FL_foot" pos="-0.002 0 -0.213"/>
          </body>
        </body>
      </body>

      <body name="FR_hip" pos="0.1934 -0.0465 0">
        <inertial pos="-0.0054 -0.00194 -0.000105" quat="0.498237 0.505462 0.499245 0.497014"
                  mass="0.678" diaginertia="0.00088403 0.000596003 0.000479967"/>
        <joint name="FR_hip_joint" class="abduction"/>
        <geom class="hip_visual" type="capsule" size="0.046" fromto="0 -0.07 0 0 -0.09 0"/>
        <body name="FR_thigh" pos="0 -0.0955 0">
          <inertial pos="-0.00374 0.0223 -0.0327" quat="0.551623 -0.0200632 0.0847635 0.829533"
                    mass="1.152" diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="FR_thigh_joint" class="front_hip"/>
          <geom name="FR_thigh" type="box" size="0.017 0.01225 0.1065" pos="0 0 -0.1065"/>
          <body name="FR_calf" pos="0 0 -0.213">
            <inertial pos="0.00629595 0.000622121 -0.141417" quat="0.703508 -0.00450087 0.00154099 0.710672"
                      mass="0.241352" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="FR_calf_joint" class="knee"/>
            <geom name="FR_calf" type="capsule" size="0.013" fromto="-0.002 0 -0.001 0.018 0 -0.185"/>
            <geom name="FR_foot" class="foot" pos="-0.002 0 -0.213"/>
            <site name="FR_foot" pos="-0.002 0 -0.213"/>
          </body>
        </body>
      </body>

      <body name="RL_hip" pos="-0.1934 0.0465 0">
        <inertial pos="0.0054 0.00194 -0.000105" quat="0.505462 0.498237 0.497014 0.499245"
                  mass="0.678" diaginertia="0.00088403 0.000596003 0.000479967"/>
        <joint name="RL_hip_joint" class="abduction"/>
        <geom class="hip_visual" type="capsule" size="0.046" fromto="0 0.07 0 0 0.09 0"/>
        <body name="RL_thigh" pos="0 0.0955 0">
          <inertial pos="-0.00374 -0.0223 -0.0327" quat="0.829533 0.0847635 -0.0200632 0.551623"
                    mass="1.152" diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="RL_thigh_joint" class="back_hip"/>
          <geom name="RL_thigh" type="box" size="0.017 0.01225 0.1065" pos="0 0 -0.1065"/>
          <body name="RL_calf" pos="0 0 -0.213">
            <inertial pos="0.00629595 -0.000622121 -0.141417" quat="0.710672 0.00154099 -0.00450087 0.703508"
                      mass="0.241352" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="RL_calf_joint" class="knee"/>
            <geom name="RL_calf" type="capsule" size="0.013" fromto="-0.002 0 -0.001 0.018 0 -0.185"/>
            <geom name="RL_foot" class="foot" pos="-0.002 0 -0.213"/>
            <site name="RL_foot" pos="-0.002 0 -0.213"/>
          </body>
        </body>
      </body>

      <body name="RR_hip" pos="-0.1934 -0.0465 0">
        <inertial pos="0.0054 -0.00194 -0.000105" quat="0.499245 0.497014 0.498237 0.505462"
                  mass="0.678" diaginertia="0.00088403 0.000596003 0.000479967"/>
        <joint name="RR_hip_joint" class="abduction"/>
        <geom class="hip_visual" type="capsule" size="0.046" fromto="0 -0.07 0 0 -0.09 0"/>
        <body name="RR_thigh" pos="0 -0.0955 0">
          <inertial pos="-0.00374 0.0223 -0.0327" quat="0.551623 -0.0200632 0.0847635 0.829533"
                    mass="1.152" diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="RR_thigh_joint" class="back_hip"/>
          <geom name="RR_thigh" type="box" size="0.017 0.01225 0.1065" pos="0 0 -0.1065"/>
          <body name="RR_calf" pos="0 0 -0.213">
            <inertial pos="0.00629595 0.000622121 -0.141417" quat="0.703508 -0.00450087 0.00154099 0.710672"
                      mass="0.241352" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="RR_calf_joint" class="knee"/>
            <geom name="RR_calf" type="capsule" size="0.013" fromto="-0.002 0 -0.001 0.018 0 -0.185"/>
            <geom name="RR_foot" class="foot" pos="-0.002 0 -0.213"/>
            <site name="RR_foot" pos="-0.002 0 -0.213"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="FL_hip" joint="FL_hip_joint" class="abduction"/>
    <motor name="FL_thigh" joint="FL_thigh_joint" class="front_hip"/>
    <motor name="FL_calf" joint="FL_calf_joint" class="knee"/>
    <motor name="FR_hip" joint="FR_hip_joint" class="abduction"/>
    <motor name="FR_thigh" joint="FR_thigh_joint" class="front_hip"/>
    <motor name="FR_calf" joint="FR_calf_joint" class="knee"/>
    <motor name="RL_hip" joint="RL_hip_joint" class="abduction"/>
    <motor name="RL_thigh" joint="RL_thigh_joint" class="back_hip"/>
    <motor name="RL_calf" joint="RL_calf_joint" class="knee"/>
    <motor name="RR_hip" joint="RR_hip_joint" class="abduction"/>
    <motor name="RR_thigh" joint="RR_thigh_joint" class="back_hip"/>
    <motor name="RR_calf" joint="RR_calf_joint" class="knee"/>
  </actuator>

  <sensor>
    <gyro name="imu_gyro" site="imu"/>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
    <!-- contact flags (1 while touching) used by the training rewards and terminations -->
    <contact name="FL_foot_contact" geom1="FL_foot" data="found" reduce="mindist"/>
    <contact name="FR_foot_contact" geom1="FR_foot" data="found" reduce="mindist"/>
    <contact name="RL_foot_contact" geom1="RL_foot" data="found" reduce="mindist"/>
    <contact name="RR_foot_contact" geom1="RR_foot" data="found" reduce="mindist"/>
    <contact name="base_contact" body1="base" data="found" reduce="mindist"/>
    <contact name="FL_thigh_contact" geom1="FL_thigh" data="found" reduce="mindist"/>
    <contact name="FR_thigh_contact" geom1="FR_thigh" data="found" reduce="mindist"/>
    <contact name="RL_thigh_contact" geom1="RL_thigh" data="found" reduce="mindist"/>
    <contact name="RR_thigh_contact" geom1="RR_thigh" data="found" reduce="mindist"/>
    <contact name="FL_calf_contact" geom1="FL_calf" data="found" reduce="mindist"/>
    <contact name="FR_calf_contact" geom1="FR_calf" data="found" reduce="mindist"/>
    <contact name="RL_calf_contact" geom1="RL_calf" data="found" reduce="mindist"/>
    <contact name="RR_calf_contact" geom1="RR_calf" data="found" reduce="mindist"/>
    <!-- foot centres in the world frame, for the swing-height reward -->
    <framepos name="FL_foot_pos" objtype="geom" objname="FL_foot"/>
    <framepos name="FR_foot_pos" objtype="geom" objname="FR_foot"/>
    <framepos name="RL_foot_pos" objtype="geom" objname="RL_foot"/>
    <framepos name="RR_foot_pos" objtype="geom" objname="RR_foot"/>
  </sensor>

  <keyframe>
    <key name="home"
         qpos="0 0 0.33 1 0 0 0
               0.1 0.8 -1.5  -0.1 0.8 -1.5  0.1 1.0 -1.5  -0.1 1.0 -1.5"
         ctrl="0 0 0 0 0 0 0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
