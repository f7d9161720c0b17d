<!-- A small second robot for the tests: a floating sphere base with two one-joint capsule legs.
     Just enough of a robot for the env, the motion pipeline, the evaluator and checkpoints. -->
<mujoco model="toy3">
  <compiler angle="radian"/>
  <option timestep="0.005"/>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <body name="base" pos="0 0 0.45">
      <freejoint name="root"/>
      <geom name="base_geom" type="sphere" size="0.1" mass="4"/>
      <body name="left_leg" pos="0 0.08 0">
        <joint name="left_hip" type="hinge" axis="0 1 0" range="-1 1" armature="0.01" damping="0.1"/>
        <geom name="left_leg_geom" type="capsule" fromto="0 0 0 0 0 -0.3" size="0.03" mass="0.5"/>
        <body name="left_foot" pos="0 0 -0.33"/>
      </body>
      <body name="right_leg" pos="0 -0.08 0">
        <joint name="right_hip" type="hinge" axis="0 1 0" range="-1 1" armature="0.01" damping="0.1"/>
        <geom name="right_leg_geom" type="capsule" fromto="0 0 0 0 0 -0.3" size="0.03" mass="0.5"/>
        <body name="right_foot" pos="0 0 -0.33"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="left_hip" joint="left_hip" kp="20" kv="1" forcerange="-10 10" ctrlrange="-10 10"/>
    <position name="right_hip" joint="right_hip" kp="20" kv="1" forcerange="-10 10" ctrlrange="-10 10"/>
  </actuator>
</mujoco>
