<!-- G1 on a flat floor, with the simulation options used for training and evaluation. -->
<mujoco model="g1_29dof_scene">
  <include file="g1.xml"/>
  <!-- 0.005 s physics step (4 substeps per 50 Hz policy step). Newton with few iterations is
       what MJX runs fastest; tests/test_model.py holds the standing and lying poses with it. -->
  <option timestep="0.005" integrator="implicitfast" solver="Newton" iterations="4"
          ls_iterations="8" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <visual>
    <global offwidth="1280" offheight="720"/>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
  </visual>
  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="512" height="512"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3" width="300" height="300"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true" reflectance="0.1"/>
  </asset>
  <worldbody>
    <light pos="0 0 3.5" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" contype="1" conaffinity="1" condim="3"
          friction="0.8 0.005 0.0001"/>
  </worldbody>
  <keyframe>
    <!-- Standing: pelvis height with the default (knees-bent) pose's feet on the floor. -->
    <key name="stand" qpos="0 0 0.756 1 0 0 0
      -0.312 0 0 0.669 -0.363 0
      -0.312 0 0 0.669 -0.363 0
      0 0 0
      0.2 0.2 0 0.6 0 0 0
      0.2 -0.2 0 0.6 0 0 0"
      ctrl="-0.312 0 0 0.669 -0.363 0 -0.312 0 0 0.669 -0.363 0 0 0 0 0.2 0.2 0 0.6 0 0 0 0.2 -0.2 0 0.6 0 0 0"/>
  </keyframe>
</mujoco>
