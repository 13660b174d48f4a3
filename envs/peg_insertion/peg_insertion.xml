<!--
  Peg insertion: a 20 mm square peg on a three-joint wrist over a plate with a square, a circular and a
  triangular hole (the robot task of section III.C of the DMM paper).

  Units: metres, kilograms, seconds; angles in the XML in degrees (MJCF default).
  The plate's top surface is the plane z = 0. With slide_z = 0 the peg tip touches that plane.

  The three hole bodies below are empty here: task.py fills each with convex box geoms (walls, 45-degree
  chamfer boxes along the top edge, an outer frame) computed from the clearance and chamfer size, so that the
  holes are real cavities for MuJoCo's convex collision and their size is a parameter
  (see task.get_model_and_assets). task.py also sets push_z's actrange from its motion constants.
-->
<mujoco model="peg_insertion">
  <include file="./common/skybox.xml"/>
  <include file="./common/visual.xml"/>
  <include file="./common/materials.xml"/>
  <asset>
    <!-- matte: the plate's pieces overlap with coplanar tops, and specular highlights would flicker there -->
    <material name="plate" rgba="0.42 0.47 0.55 1" specular="0" shininess="0" reflectance="0"/>
  </asset>

  <!-- Prototype-proven contact settings: no margin/gap (a margin made resting contacts pop in and out), stiff
       but stable solref/solimp at a 2 ms step; implicitfast integrates the servos' damping implicitly.
       Elliptic friction cones: with pyramidal ones a peg resting on the chamfer crept and lost contact every
       ~28 ms (stick-slip); elliptic cones hold it. -->
  <option timestep="0.002" integrator="implicitfast" cone="elliptic"/>

  <default>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001" friction="0.3" margin="0" gap="0"/>
    <default class="plate">
      <!-- The plate collides with the peg only (never with itself), and is static. -->
      <geom type="box" contype="0" conaffinity="1" material="plate" group="0"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1" material="self"/>
    </default>
  </default>

  <worldbody>
    <light name="light" pos="0 -0.1 0.6" dir="0 0.2 -1" castshadow="false"/>
    <camera name="fixed" pos="0 -0.32 0.22" xyaxes="1 0 0 0 0.55 0.83"/>
    <camera name="closeup" pos="0 -0.12 0.08" xyaxes="1 0 0 0 0.5 0.87"/>
    <geom name="floor" type="plane" pos="0 0 -0.06" size="0.4 0.4 0.01" material="grid" contype="0"
          conaffinity="0"/>
    <geom name="stand" class="visual" type="box" pos="0 0 -0.04" size="0.11 0.04 0.02" material="decoration"/>

    <!-- Hole inserts, seated side by side along x. Mocap bodies: static for the physics, but their yaw can be
         set per episode (the optional hole-yaw randomisation). -->
    <body name="square_hole" pos="-0.07 0 0" mocap="true"/>
    <body name="circle_hole" pos="0 0 0" mocap="true"/>
    <body name="triangle_hole" pos="0.07 0 0" mocap="true"/>

    <!-- The wrist: gantry carriage (slide x) -> push slider (slide z) -> rotary wrist (hinge z) -> peg.
         Gravity compensation on every moving body, as on a real arm's controller; the wrist force sensor
         still reads the peg's weight, so the task tares it in free air. -->
    <body name="carriage" pos="0 0 0.1" gravcomp="1">
      <joint name="slide_x" type="slide" axis="1 0 0" range="-0.1 0.1"/>
      <geom name="carriage" class="visual" type="box" size="0.03 0.03 0.01" pos="0 0 0.05" mass="1.0"/>
      <body name="slider" gravcomp="1">
        <joint name="slide_z" type="slide" axis="0 0 1" range="-0.015 0.04"/>
        <geom name="slider" class="visual" type="cylinder" size="0.012 0.02" pos="0 0 0.025" mass="0.2"/>
        <body name="wrist" gravcomp="1">
          <!-- armature: the rotary motor's reflected inertia; it keeps the stiff rotation servo stable. -->
          <joint name="hinge_z" type="hinge" axis="0 0 1" range="-50 50" armature="0.0005"/>
          <geom name="wrist" class="visual" type="cylinder" size="0.02 0.005" pos="0 0 -0.005" mass="0.1"/>
          <geom name="wrist_mark" class="visual" type="box" size="0.004 0.002 0.001" pos="0.016 0 0.001"
                mass="0.001" rgba="0.9 0.2 0.2 1"/>
          <!-- the F/T sensor and tool adapter between the flange and the peg (visual) -->
          <geom name="adapter" class="visual" type="cylinder" size="0.008 0.015" pos="0 0 -0.025" mass="0.01"/>
          <body name="peg" pos="0 0 -0.07" gravcomp="1">
            <!-- force/torque sensor site: the flange between wrist and peg. -->
            <site name="wrist_ft" pos="0 0 0.03" size="0.004"/>
            <!-- touch sensor site: a thin box around the peg tip. -->
            <site name="tip" type="box" pos="0 0 -0.03" size="0.0105 0.0105 0.003" rgba="0.2 0.8 0.2 0.3"/>
            <geom name="peg" type="box" size="0.01 0.01 0.03" mass="0.1" contype="1" conaffinity="0"
                  material="effector"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- Position servos. kv is critical damping for the moved mass (1.4 kg in x; 5.3e-4 kg m^2 in yaw). -->
    <position name="move_x" joint="slide_x" kp="100000" kv="750"/>
    <!-- Stiff rotation servo (kp 20 N m/rad): contact torques turn the peg by well under a degree. -->
    <position name="rotate" joint="hinge_z" kp="20" kv="0.2"/>
    <!-- Push servo: ctrl is the target's velocity (m/s); its integral (the act) is the z target, limited to
         [press depth, hover height]. kp is the wrist's axial stiffness (N/m): the force read while blocked is
         kp * (how far the target went past the peg), so it tells how deep the peg got, not a fixed limit. -->
    <general name="push_z" joint="slide_z" dyntype="integrator" gaintype="fixed" gainprm="5000"
             biastype="affine" biasprm="0 -5000 0" actlimited="true" actrange="-0.003 0.0015"
             ctrllimited="true" ctrlrange="-0.1 0.1" forcelimited="true" forcerange="-40 40"/>
    <!-- Its damping with velocity feed-forward: force kv * (target velocity - velocity), ctrl = the same
         target velocity as push_z. The peg then follows the ramp without lag in free air, and while it is
         blocked the reading settles to the spring's force once the ramp stops. -->
    <velocity name="push_z_damping" joint="slide_z" kv="90" ctrllimited="true" ctrlrange="-0.1 0.1"/>
  </actuator>

  <sensor>
    <force name="wrist_force" site="wrist_ft"/>
    <torque name="wrist_torque" site="wrist_ft"/>
    <touch name="tip_touch" site="tip"/>
  </sensor>
</mujoco>
