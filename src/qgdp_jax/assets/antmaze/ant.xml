<!-- D4RL's AntMaze ant (d4rl/locomotion/assets/ant.xml) with its action normalization folded
     into the motors: D4RL's motors take ctrlrange +-30 with gear 1 behind a wrapper that maps
     actions in [-1, 1] to +-30; here ctrlrange is [-1, 1] and gear 30 (same joint torques).
     Timestep 0.02, RK4; the env steps 5 frames per action (10 Hz). No textures (not rendered).
     qgdp_jax.antmaze.maze_xml adds the custom numeric max_geom_pairs (first), the wall boxes
     and, for the directional task, nothing else. -->
<mujoco model="ant">
  <compiler inertiafromgeom="true" angle="degree"/>
  <option timestep="0.02" integrator="RK4"/>
  <default>
    <joint limited="true" armature="1" damping="1"/>
    <geom condim="3" conaffinity="0" margin="0.01" friction="1 0.5 0.5" solref=".02 1"
          solimp=".8 .8 .01" rgba="0.8 0.6 0.4 1" density="5.0"/>
  </default>
  <worldbody>
    <light directional="true" diffuse="1 1 1" specular=".1 .1 .1" pos="0 0 1.3" dir="0 0 -1.3"/>
    <geom name="floor" pos="0 0 0" size="40 40 40" type="plane" conaffinity="1" condim="3"
          rgba="0.8 0.9 0.8 1"/>
    <body name="torso" pos="0 0 0.75">
      <geom name="torso_geom" type="sphere" size="0.25" pos="0 0 0" rgba="0.3 0.9 0.5 1"/>
      <joint name="root" type="free" limited="false" pos="0 0 0" axis="0 0 1" margin="0.01"
             armature="0" damping="0"/>
      <body name="front_left_leg" pos="0 0 0">
        <geom name="aux_1_geom" type="capsule" size="0.08" fromto="0 0 0 0.2 0.2 0"/>
        <body name="aux_1" pos="0.2 0.2 0">
          <joint name="hip_1" type="hinge" pos="0 0 0" axis="0 0 1" range="-30 30"/>
          <geom name="left_leg_geom" type="capsule" size="0.08" fromto="0 0 0 0.2 0.2 0"/>
          <body pos="0.2 0.2 0">
            <joint name="ankle_1" type="hinge" pos="0 0 0" axis="-1 1 0" range="30 70"/>
            <geom name="left_ankle_geom" type="capsule" size="0.08" fromto="0 0 0 0.4 0.4 0"/>
          </body>
        </body>
      </body>
      <body name="front_right_leg" pos="0 0 0">
        <geom name="aux_2_geom" type="capsule" size="0.08" fromto="0 0 0 -0.2 0.2 0"/>
        <body name="aux_2" pos="-0.2 0.2 0">
          <joint name="hip_2" type="hinge" pos="0 0 0" axis="0 0 1" range="-30 30"/>
          <geom name="right_leg_geom" type="capsule" size="0.08" fromto="0 0 0 -0.2 0.2 0"/>
          <body pos="-0.2 0.2 0">
            <joint name="ankle_2" type="hinge" pos="0 0 0" axis="1 1 0" range="-70 -30"/>
            <geom name="right_ankle_geom" type="capsule" size="0.08" fromto="0 0 0 -0.4 0.4 0"/>
          </body>
        </body>
      </body>
      <body name="back_leg" pos="0 0 0">
        <geom name="aux_3_geom" type="capsule" size="0.08" fromto="0 0 0 -0.2 -0.2 0"/>
        <body name="aux_3" pos="-0.2 -0.2 0">
          <joint name="hip_3" type="hinge" pos="0 0 0" axis="0 0 1" range="-30 30"/>
          <geom name="back_leg_geom" type="capsule" size="0.08" fromto="0 0 0 -0.2 -0.2 0"/>
          <body pos="-0.2 -0.2 0">
            <joint name="ankle_3" type="hinge" pos="0 0 0" axis="-1 1 0" range="-70 -30"/>
            <geom name="third_ankle_geom" type="capsule" size="0.08" fromto="0 0 0 -0.4 -0.4 0"/>
          </body>
        </body>
      </body>
      <body name="right_back_leg" pos="0 0 0">
        <geom name="aux_4_geom" type="capsule" size="0.08" fromto="0 0 0 0.2 -0.2 0"/>
        <body name="aux_4" pos="0.2 -0.2 0">
          <joint name="hip_4" type="hinge" pos="0 0 0" axis="0 0 1" range="-30 30"/>
          <geom name="rightback_leg_geom" type="capsule" size="0.08" fromto="0 0 0 0.2 -0.2 0"/>
          <body pos="0.2 -0.2 0">
            <joint name="ankle_4" type="hinge" pos="0 0 0" axis="1 1 0" range="30 70"/>
            <geom name="fourth_ankle_geom" type="capsule" size="0.08" fromto="0 0 0 0.4 -0.4 0"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="hip_4" ctrlrange="-1 1" ctrllimited="true" gear="30"/>
    <motor joint="ankle_4" ctrlrange="-1 1" ctrllimited="true" gear="30"/>
    <motor joint="hip_1" ctrlrange="-1 1" ctrllimited="true" gear="30"/>
    <motor joint="ankle_1" ctrlrange="-1 1" ctrllimited="true" gear="30"/>
    <motor joint="hip_2" ctrlrange="-1 1" ctrllimited="true" gear="30"/>
    <motor joint="ankle_2" ctrlrange="-1 1" ctrllimited="true" gear="30"/>
    <motor joint="hip_3" ctrlrange="-1 1" ctrllimited="true" gear="30"/>
    <motor joint="ankle_3" ctrlrange="-1 1" ctrllimited="true" gear="30"/>
  </actuator>
</mujoco>
