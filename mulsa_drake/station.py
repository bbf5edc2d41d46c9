"""The multisensory Panda station: one builder from a typed Scenario.

``build_station(scenario)`` returns a :class:`Station` whose ``diagram`` holds the
MultibodyPlant (discrete SAP, hydroelastic contact) with the Panda, its
gel-padded hand and the task scene, SceneGraph, the arm's differential IK and
gravity compensation, the gripper's force control, the third-person camera and
(when their modules are present in the scenario) the GelSight pads and the
contact microphone.

Exported ports (``<instance>.<signal>``):

inputs
  ``action``                       discrete action (d,) in {-1, 0, 1} at the policy rate
  ``panda_hand.grip``              optional (1,): 1 grip (default), 0 open
outputs
  ``panda.position_measured``      (7,) rad
  ``panda.velocity_estimated``     (7,) rad/s
  ``panda.state_estimated``        (14,)
  ``panda.position_commanded``     (7,) diff-IK joint command
  ``panda.tcp_pose_measured``      RigidTransform X_WT of the fingertip centre frame
  ``panda.tcp_pose_commanded``     RigidTransform, the interpolated goal
  ``panda_hand.state_measured``    (4,) finger openings (m) and rates
  ``command.displacement``         (d,) accumulated commanded displacement s
  ``command.step``                 (d,) the Cartesian step of the last tick
  ``camera.rgb_image``             ImageRgba8U (320 x 240 by default), if the camera is on
  ``gelsight_left.tactile_image``  ImageRgb8U (400 x 300), GelSight RGB image at 30 Hz; likewise
  ``gelsight_right.tactile_image`` for the right pad (see mulsa_drake.sensors.gelsight):
  ``gelsight_left.pressure_map``   ImageDepth32F, contact pressure (Pa) on the same grid
  ``gelsight_right.pressure_map``
  ``gelsight_left.marker_displacement``   (10 x 14 x 3,) marker displacements (mm) in the pad frame
  ``gelsight_right.marker_displacement``
  ``gelsight_left.contact_wrench`` (6,) [torque; force] on the pad in its sensing frame
  ``gelsight_right.contact_wrench``
  ``microphone.audio``             (441,) the newest 10 ms block of the contact microphone (44.1 kHz)
  ``microphone.audio_buffer``      (176400,) the last 4 s, oldest first (see mulsa_drake.sensors.microphone)
  ``microphone.sample_count``      (1,) samples synthesised so far
  ``object.force_W``               (3,) N, contact force of the scene on the held object
                                   (what the grasp feels beyond the object's weight; privileged)
pouring only (mulsa_drake.tasks.pouring / .beads)
  ``scale.mass_g``                 (1,) g, the scale under the fixed cup (0.1 g, first-order lag)
  ``beads.held_g``                 (1,) g of beads in the held cup (privileged, as the rest)
  ``beads.in_flight_g``            (1,) g falling between the cups
  ``beads.landed_g``               (1,) g in the fixed cup
  ``beads.spilled_g``              (1,) g that missed the fixed cup
  ``beads.outflow_g_per_s``        (1,) g/s leaving the held cup
  ``beads.landing_flow_g_per_s``   (1,) g/s landing in the fixed cup
  ``beads.tilt``                   (1,) rad, the held cup's axis from the vertical
  ``beads.excitation``             (8,) the bead sound fed to ``microphone.external_excitation``
  ``plant.contact_results``        ContactResults (privileged, for analysis and sensors)
  ``plant.body_poses``             body poses (privileged)
  ``plant.state``                  full plant state (privileged)
  ``scene_graph.query_object``     QueryObject
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    MakeRenderEngineVtk,
    Meshcat,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    RenderEngineVtkParams,
    Role,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import PdControllerGains
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import Adder, ConstantVectorSource, Demultiplexer, Multiplexer, ZeroOrderHold

from mulsa_drake import geometry as g
from mulsa_drake.config import Scenario
from mulsa_drake.control.arm import (
    ControlModel,
    PoseToBus,
    TcpStiffness,
    make_control_model,
    make_diff_ik,
    make_gravity_compensation,
    tcp_goal_name,
)
from mulsa_drake.control.cartesian import ActionSpace, CartesianDisplacementCommand
from mulsa_drake.control.gripper import GripperForceController
from mulsa_drake.paths import add_model_packages, model_url
from mulsa_drake.sensors.camera import add_rgb_camera
from mulsa_drake.sensors.gel_shear import AddGelShearCompliance
from mulsa_drake.sensors.gelsight import AddGelSightSensor, find_pad_geometry
from mulsa_drake.sensors.gelsight_render import config_replace
from mulsa_drake.sensors.microphone import AddContactMicrophone

MICROPHONE_PORTS = ("audio", "audio_buffer", "sample_count")
GELSIGHT_PORTS = ("tactile_image", "pressure_map", "marker_displacement", "contact_wrench")


class FramePose(LeafSystem):
    """X_WF of a frame F fixed on a body, from the plant's ``body_poses``."""

    def __init__(self, body_index: int, X_BF: RigidTransform):
        super().__init__()
        self._body = int(body_index)
        self._X_BF = X_BF
        self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self.DeclareAbstractOutputPort("X_WF", lambda: AbstractValue.Make(RigidTransform()), self._calc)

    def _calc(self, context, output):
        X_WB = self.get_input_port().Eval(context)[self._body]
        output.set_value(X_WB @ self._X_BF)


@dataclass
class Station:
    """A built station: the diagram and the handles tasks and tools need."""

    scenario: Scenario
    diagram: object
    plant: object
    scene_graph: object
    arm: object  # ModelInstanceIndex
    hand: object
    scene: object  # task scene handles (e.g. tasks.packing.PackingScene)
    control_model: ControlModel
    command: CartesianDisplacementCommand
    diff_ik: object
    meshcat: Meshcat | None = None
    visualizer: MeshcatVisualizer | None = None
    systems: dict = field(default_factory=dict)
    # side -> sensors.gel_shear.GelShear when robot.gel_shear is enabled
    gel_shear: dict = field(default_factory=dict)

    @property
    def action_space(self) -> ActionSpace:
        return self.command.space

    def port_names(self) -> tuple[list[str], list[str]]:
        d = self.diagram
        return ([d.get_input_port(i).get_name() for i in range(d.num_input_ports())],
                [d.get_output_port(i).get_name() for i in range(d.num_output_ports())])

    def set_episode_seed(self, root_context, seed: int) -> None:
        """Seeds the stochastic sensors (microphone noise and scraping) for one episode."""
        if "microphone" in self.systems:
            mic = self.systems["microphone"]
            mic.set_seed(mic.GetMyMutableContextFromRoot(root_context), seed)

    def tcp_frame(self):
        return self.plant.GetFrameByName("panda_hand_tcp", self.hand)


DRAKE_MODELS_PANDA = "package://drake_models/franka_description/urdf/panda_arm.urdf"


def _add_panda(plant, parser, use_drake_models: bool = False) -> tuple[object, object]:
    """Adds the arm (instance ``panda``) and the GelSight hand (``panda_hand``)."""
    if use_drake_models:
        # Drake's own Panda (same kinematics, its meshes); fetched by Drake at run
        # time, so it needs the network or a local drake_models checkout.
        try:
            arm = parser.AddModels(url=DRAKE_MODELS_PANDA)[0]
        except Exception as e:  # noqa: BLE001 - any failure means the package is unavailable
            raise ValueError(
                "robot.use_drake_models_meshes needs Drake's drake_models package, which could "
                f"not be loaded ({e}); set it to false to use mulsa_drake's own Panda"
            ) from None
        plant.RenameModelInstance(arm, "panda")
    else:
        arm = parser.AddModels(url=model_url("panda/panda_arm.urdf"))[0]
    hand = parser.AddModels(url=model_url("panda/panda_hand_gelsight.urdf"))[0]
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("panda_link0", arm))
    plant.WeldFrames(
        plant.GetFrameByName("panda_link8", arm), plant.GetFrameByName("panda_hand", hand),
        RigidTransform(RotationMatrix.MakeZRotation(g.HAND_YAW_ON_FLANGE)),
    )
    return arm, hand


def _task_module(task: str):
    if task == "packing":
        from mulsa_drake.tasks import packing
        return packing
    if task == "pouring":
        from mulsa_drake.tasks import pouring
        return pouring
    raise ValueError(f"task {task!r} has no scene yet; allowed: packing, pouring")


def build_station(scenario: Scenario, *, meshcat: Meshcat | None = None,
                  hold_ik_velocity: bool = True) -> Station:
    """Builds the station diagram for ``scenario`` (see the module docstring for ports).

    ``hold_ik_velocity=False`` feeds the joint PD diff IK's live commanded velocity (the
    diff-IK QP re-solved at every plant step, as before the hold; for benchmarks)."""
    scenario.validate()
    task = _task_module(scenario.task)
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(
            time_step=scenario.plant.time_step,
            contact_model=scenario.plant.contact_model,
            discrete_contact_approximation=scenario.plant.discrete_contact_approximation,
            use_sampled_output_ports=scenario.plant.use_sampled_output_ports,
        ),
        builder,
    )
    parser = Parser(plant)
    add_model_packages(parser.package_map())
    arm, hand = _add_panda(plant, parser, scenario.robot.use_drake_models_meshes)
    scene = task.add_scene(plant, parser, scenario)
    gel_shear = {}
    if scenario.robot.gel_shear.enabled:
        gs = scenario.robot.gel_shear
        for side in ("left", "right"):
            finger = plant.GetBodyByName(f"panda_{side}finger", hand)
            pad = find_pad_geometry(plant, scene_graph, finger, "gelsight_pad")
            gel_shear[side] = AddGelShearCompliance(
                plant, scene_graph, pad, plant.GetFrameByName(f"gelsight_{side}", hand),
                shear_stiffness=gs.shear_stiffness, twist_stiffness=gs.twist_stiffness,
                damping_time=gs.damping_time, link_mass=gs.link_mass, name=f"gelsight_{side}_gel")
    for i in range(7):
        plant.get_mutable_joint_actuator(
            plant.GetJointActuatorByName(f"panda_motor{i + 1}", arm).index()
        ).set_controller_gains(
            PdControllerGains(p=scenario.robot.kp[i], d=scenario.robot.kd[i])
        )
    plant.Finalize()

    # Arm: action -> goal pose -> diff IK -> joint PD (+ gravity feed-forward).
    # The gel-shear bodies (robot.gel_shear) have gravity off: no weight to compensate.
    payload_mass, p_FlangePayload = _payload(plant, [hand], scene)
    control_model = make_control_model(payload_mass, p_FlangePayload)
    space = task.action_space(scenario)
    command = builder.AddNamedSystem("command", CartesianDisplacementCommand(space, scenario.policy_rate_hz))
    to_bus = builder.AddNamedSystem("goal_bus", PoseToBus(tcp_goal_name(control_model)))
    diff_ik = builder.AddSystem(make_diff_ik(
        control_model, rate_hz=scenario.robot.diff_ik_rate_hz,
        max_speed=scenario.robot.max_tcp_speed, max_angular_speed=scenario.robot.max_tcp_angular_speed,
    ))
    builder.Connect(command.GetOutputPort("X_WT_desired"), to_bus.get_input_port())
    builder.Connect(to_bus.get_output_port(), diff_ik.GetInputPort("desired_poses"))
    builder.Connect(plant.get_state_output_port(arm), diff_ik.GetInputPort("estimated_state"))
    mux = builder.AddNamedSystem("desired_state_mux", Multiplexer([7, 7]))
    builder.Connect(diff_ik.GetOutputPort("commanded_position"), mux.get_input_port(0))
    # The joint PD's velocity target: diff IK's commanded velocity, held between its
    # updates. Read live, it is direct feedthrough of the goal pose, which the command
    # interpolates in time, so every plant step would re-solve the diff-IK QP and
    # re-evaluate the goal in Python (at 2 ms: 700 QPs per simulated second, not 200).
    ik_velocity = diff_ik.GetOutputPort("commanded_velocity")
    if hold_ik_velocity:
        ik_hold = builder.AddNamedSystem("ik_velocity_hold", ZeroOrderHold(1.0 / scenario.robot.diff_ik_rate_hz, 7))
        builder.Connect(ik_velocity, ik_hold.get_input_port())
        ik_velocity = ik_hold.get_output_port()
    builder.Connect(ik_velocity, mux.get_input_port(1))
    builder.Connect(mux.get_output_port(), plant.get_desired_state_input_port(arm))
    gravity = builder.AddSystem(make_gravity_compensation(control_model))
    builder.Connect(plant.get_state_output_port(arm), gravity.get_input_port_estimated_state())
    arm_torque = gravity.get_output_port_generalized_force()
    tcp_stiffness = None
    if any(k > 0 for k in scenario.robot.tcp_stiffness):
        tcp_stiffness = builder.AddNamedSystem("tcp_stiffness", TcpStiffness(
            control_model, scenario.robot.tcp_stiffness, rate_hz=scenario.robot.diff_ik_rate_hz))
        builder.Connect(plant.get_state_output_port(arm), tcp_stiffness.GetInputPort("estimated_state"))
        builder.Connect(diff_ik.GetOutputPort("commanded_position"),
                        tcp_stiffness.GetInputPort("commanded_position"))
        arm_adder = builder.AddNamedSystem("arm_torque", Adder(2, 7))
        builder.Connect(arm_torque, arm_adder.get_input_port(0))
        builder.Connect(tcp_stiffness.get_output_port(), arm_adder.get_input_port(1))
        arm_torque = arm_adder.get_output_port()
    builder.Connect(arm_torque, plant.get_actuation_input_port(arm))
    posture = builder.AddNamedSystem("nominal_posture", ConstantVectorSource(np.asarray(g.PANDA_READY_Q)))
    builder.Connect(posture.get_output_port(), diff_ik.GetInputPort("nominal_posture"))

    # Hand: force control.
    gripper = builder.AddNamedSystem("gripper", GripperForceController(scenario.robot.grip_force))
    builder.Connect(plant.get_state_output_port(hand), gripper.GetInputPort("state"))
    builder.Connect(gripper.get_output_port(), plant.get_actuation_input_port(hand))

    # Measurements.
    tcp = plant.GetFrameByName("panda_hand_tcp", hand)
    tcp_pose = builder.AddNamedSystem(
        "tcp_pose", FramePose(tcp.body().index(), tcp.GetFixedPoseInBodyFrame())
    )
    builder.Connect(plant.get_body_poses_output_port(), tcp_pose.get_input_port())
    systems = {"gripper": gripper, "tcp_pose": tcp_pose, "gravity": gravity, "mux": mux}
    if tcp_stiffness is not None:
        systems["tcp_stiffness"] = tcp_stiffness

    builder.ExportInput(command.GetInputPort("action"), "action")
    builder.ExportInput(gripper.GetInputPort("grip"), "panda_hand.grip")
    demux_names = [
        (plant.get_state_output_port(arm), "panda.state_estimated"),
        (diff_ik.GetOutputPort("commanded_position"), "panda.position_commanded"),
        (tcp_pose.get_output_port(), "panda.tcp_pose_measured"),
        (command.GetOutputPort("X_WT_desired"), "panda.tcp_pose_commanded"),
        (plant.get_state_output_port(hand), "panda_hand.state_measured"),
        (command.GetOutputPort("displacement"), "command.displacement"),
        (command.GetOutputPort("command"), "command.step"),
    ]
    arm_demux = builder.AddNamedSystem("panda_state_demux", Demultiplexer([7, 7]))
    builder.Connect(plant.get_state_output_port(arm), arm_demux.get_input_port())
    builder.ExportOutput(arm_demux.get_output_port(0), "panda.position_measured")
    builder.ExportOutput(arm_demux.get_output_port(1), "panda.velocity_estimated")
    for port, name in demux_names:
        builder.ExportOutput(port, name)

    if scenario.camera.enabled:
        scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
        camera = add_rgb_camera(builder, scene_graph, scenario.camera, renderer="vtk")
        systems["camera"] = camera
        builder.ExportOutput(camera.color_image_output_port(), "camera.rgb_image")

    if scenario.gelsight.enabled:
        for i, side in enumerate(("left", "right")):
            config = config_replace(scenario.gelsight.sensor, seed=2 * scenario.gelsight.sensor.seed + i)
            pad_body = gel_shear[side].body if gel_shear else f"panda_{side}finger"
            sensor = AddGelSightSensor(
                builder, plant, scene_graph, pad_body, "gelsight_pad", f"gelsight_{side}",
                config, name=f"gelsight_{side}", model_instance=hand,
            )
            systems[f"gelsight_{side}"] = sensor
            for port in GELSIGHT_PORTS:
                builder.ExportOutput(sensor.GetOutputPort(port), f"gelsight_{side}.{port}")

    if scenario.microphone.enabled:
        mic = AddContactMicrophone(
            builder, plant, scene.microphone_body.name(), model_instance=scene.microphone_body.model_instance(),
            config=scenario.microphone.sensor, material_lookup=scene.materials, scene_graph=scene_graph,
            name="microphone",
        )
        systems["microphone"] = mic
        for port in MICROPHONE_PORTS:
            builder.ExportOutput(mic.GetOutputPort(port), f"microphone.{port}")

    task.add_task_systems(builder, plant, scene_graph, scene, scenario, systems)

    builder.ExportOutput(plant.get_contact_results_output_port(), "plant.contact_results")
    builder.ExportOutput(plant.get_body_poses_output_port(), "plant.body_poses")
    builder.ExportOutput(plant.get_state_output_port(), "plant.state")
    builder.ExportOutput(scene_graph.get_query_output_port(), "scene_graph.query_object")

    visualizer = None
    if meshcat is not None:
        visualizer = MeshcatVisualizer.AddToBuilder(
            builder, scene_graph, meshcat,
            MeshcatVisualizerParams(publish_period=1 / 30.0, role=Role.kIllustration),
        )
    diagram = builder.Build()
    diagram.set_name("mulsa_station")
    return Station(
        scenario=scenario, diagram=diagram, plant=plant, scene_graph=scene_graph, arm=arm,
        hand=hand, scene=scene, control_model=control_model, command=command, diff_ik=diff_ik,
        meshcat=meshcat, visualizer=visualizer, systems=systems, gel_shear=gel_shear,
    )


def _payload(plant, instances, scene) -> tuple[float, np.ndarray]:
    """Mass and flange-frame COM of the instances' bodies + held object (for gravity comp)."""
    ctx = plant.CreateDefaultContext()
    flange = plant.GetFrameByName("panda_link8")
    X_WF = flange.CalcPoseInWorld(ctx)
    bodies = [plant.get_body(b) for m in instances for b in plant.GetBodyIndices(m)]
    masses, coms = [], []
    for b in bodies:
        m = b.default_mass()
        p_BBcm = b.default_com()
        masses.append(m)
        coms.append(X_WF.inverse() @ (b.EvalPoseInWorld(ctx) @ p_BBcm))
    obj_mass = scene.held_object_mass
    masses.append(obj_mass)
    X_FlangeTcp = RigidTransform(RotationMatrix.MakeZRotation(g.HAND_YAW_ON_FLANGE), [0, 0, g.FINGERTIP_Z])
    coms.append((X_FlangeTcp @ scene.X_TO).translation())
    m_total = float(sum(masses))
    com = sum(m * c for m, c in zip(masses, coms)) / m_total
    return m_total, np.asarray(com)
