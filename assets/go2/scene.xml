<mujoco model="go2 scene">
  <!-- Flat ground for the Go2 at the training physics rate (200 Hz); ground friction 1.0 as in
       unitree_rl_gym (a contact takes the larger of its two geoms' frictions). impratio 10 stops the
       slow soft-contact creep of standing feet (Menagerie uses 100 with elliptic cones, which halves
       the batched step rate here). -->
  <include file="go2.xml"/>

  <option timestep="0.005" impratio="10"/>

  <statistic center="0 0 0.1" extent="0.8"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="-130" elevation="-20" offwidth="1280" offheight="720"/>
  </visual>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="32" height="192"/>
    <texture type="2d" name="groundplane" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4"
             rgb2="0.1 0.2 0.3" markrgb="0.8 0.8 0.8" width="100" height="100"/>
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="5 5" reflectance="0.2"/>
  </asset>

  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <geom name="floor" size="0 0 0.05" type="plane" material="groundplane" friction="1.0"
          contype="1" conaffinity="1" condim="3"/>
  </worldbody>
</mujoco>
