"""TfTree: chains in either direction against hand-composed matrices, interpolation against a
hand computation, the hold at the ends, every refusal, and a tree read from a log that another
tool's serializer (rosbags' CDR into mcap's writer) wrote."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer
from scipy.spatial.transform import Rotation

from da4ad.io import schemas as S
from da4ad.io.errors import InputError
from da4ad.io.reader import LogReader
from da4ad.io.records import DecodeFailure, ImuSample, StaticTransform
from da4ad.io.tf_tree import TfError, TfTree

T0 = 1_700_000_000_000_000_000  # ns
S_NS = 1_000_000_000


def rigid(rpy_deg: tuple[float, float, float], xyz: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    T[:3, 3] = xyz
    return T


def yaw_T(yaw_deg: float, xyz: tuple[float, float, float]) -> np.ndarray:
    """Written out by hand (no scipy): a rotation about z and a translation."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return np.array([[c, -s, 0.0, xyz[0]], [s, c, 0.0, xyz[1]], [0.0, 0.0, 1.0, xyz[2]],
                     [0.0, 0.0, 0.0, 1.0]])


A = rigid((10, -20, 30), (1.0, 2.0, 3.0))
B = rigid((-5, 40, 170), (-0.5, 0.25, 1.5))
C = rigid((180, 0, 0), (0.1, 0.0, -0.2))  # an IMU mounted upside down
D = rigid((-90, 0, -90), (1.5, 0.0, 1.6))  # a camera: optical axes


def static_tree() -> TfTree:
    """map -> odom -> base_link -> imu, and base_link -> camera (a branch)."""
    tree = TfTree()
    tree.add_static([StaticTransform("map", "odom", A), StaticTransform("odom", "base_link", B),
                     StaticTransform("base_link", "imu", C),
                     StaticTransform("/base_link", "camera", D)])  # tf2 strips a leading slash
    return tree


def test_a_chain_of_four_frames_is_the_composed_matrices_in_either_direction() -> None:
    tree = static_tree()
    assert tree.frames() == ["base_link", "camera", "imu", "map", "odom"]
    np.testing.assert_allclose(tree.lookup("map", "imu"), A @ B @ C, atol=1e-12)
    np.testing.assert_allclose(tree.lookup("imu", "map"), np.linalg.inv(A @ B @ C), atol=1e-12)
    # across the branch: up from imu to base_link, down to the camera
    np.testing.assert_allclose(tree.lookup("imu", "camera"), np.linalg.inv(C) @ D, atol=1e-12)
    np.testing.assert_allclose(tree.lookup("camera", "/imu"), np.linalg.inv(D) @ C, atol=1e-12)
    np.testing.assert_array_equal(tree.lookup("odom", "odom"), np.eye(4))
    assert tree.is_static("map", "camera") and tree.span("map", "camera") is None
    assert tree.parent("imu") == "base_link" and tree.parent("map") is None
    # a static edge given again replaces the earlier one (a re-latched /tf_static)
    tree.add_static([StaticTransform("base_link", "imu", D)])
    np.testing.assert_allclose(tree.lookup("base_link", "imu"), D, atol=1e-15)


def dynamic_tree(hold_ns: int = 50_000_000) -> TfTree:
    """map -> odom (static) -> base_link (/tf at T0 and T0 + 1 s) -> imu (static)."""
    tree = TfTree(hold_ns=hold_ns)
    tree.add_static([StaticTransform("map", "odom", A), StaticTransform("base_link", "imu", C)])
    tree.add_dynamic([StaticTransform("odom", "base_link", yaw_T(90.0, (2.0, 4.0, 0.0)), T0 + S_NS),
                      StaticTransform("odom", "base_link", yaw_T(0.0, (0.0, 0.0, 0.0)), T0)])
    return tree


def test_a_dynamic_edge_interpolates_linearly_and_by_slerp() -> None:
    tree = dynamic_tree()
    # a quarter of the way: translation a quarter of (2, 4, 0); yaw a quarter of 90 deg (slerp
    # about one fixed axis is linear in the angle)
    want_odom_bl = yaw_T(22.5, (0.5, 1.0, 0.0))
    got = tree.lookup("odom", "base_link", T0 + S_NS // 4)
    np.testing.assert_allclose(got, want_odom_bl, atol=1e-12)
    np.testing.assert_allclose(tree.lookup("map", "imu", T0 + S_NS // 4), A @ want_odom_bl @ C,
                               atol=1e-12)
    np.testing.assert_allclose(tree.lookup("imu", "map", T0 + S_NS // 4),
                               np.linalg.inv(A @ want_odom_bl @ C), atol=1e-12)
    # the samples themselves, and lookup_many agreeing with lookup
    stamps = np.array([T0, T0 + S_NS // 4, T0 + S_NS], np.int64)
    many = tree.lookup_many("odom", "base_link", stamps)
    np.testing.assert_allclose(many[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(many[1], want_odom_bl, atol=1e-12)
    np.testing.assert_allclose(many[2], yaw_T(90.0, (2.0, 4.0, 0.0)), atol=1e-12)
    assert not tree.is_static("map", "imu") and tree.span("imu", "map") == (T0, T0 + S_NS)
    assert tree.is_static("map", "odom")


def test_the_ends_are_held_within_the_tolerance_only() -> None:
    tree = dynamic_tree(hold_ns=50_000_000)
    np.testing.assert_allclose(tree.lookup("odom", "base_link", T0 + S_NS + 49_000_000),
                               yaw_T(90.0, (2.0, 4.0, 0.0)), atol=1e-12)
    np.testing.assert_allclose(tree.lookup("odom", "base_link", T0 - 50_000_000), np.eye(4),
                               atol=1e-12)
    with pytest.raises(TfError) as err:
        tree.lookup("map", "imu", T0 + S_NS + 51_000_000)
    msg = str(err.value)
    assert "\n" not in msg and "'odom' -> 'base_link'" in msg
    assert f"{(T0 + S_NS + 51_000_000) / 1e9:.6f} s" in msg  # the stamp asked for
    assert f"{T0 / 1e9:.6f} s .. {(T0 + S_NS) / 1e9:.6f} s" in msg and "0.05 s" in msg
    with pytest.raises(TfError, match="needs a stamp.*'odom' -> 'base_link'"):
        tree.lookup("map", "imu")
    # a single sample is held, within the tolerance, on both sides
    one = TfTree(hold_ns=10)
    one.add_dynamic([StaticTransform("odom", "base_link", B, T0)])
    np.testing.assert_allclose(one.lookup("base_link", "odom", T0 + 10), np.linalg.inv(B))
    with pytest.raises(TfError, match="cover"):
        one.lookup("base_link", "odom", T0 - 11)


def test_refusals_are_one_line_errors_naming_the_frames() -> None:
    tree = dynamic_tree()
    with pytest.raises(TfError) as err:
        tree.add_dynamic([StaticTransform("map", "imu", A, T0)])
    assert str(err.value) == ("tf: frame 'imu' has two parents: 'base_link' (static) and 'map' "
                              "(dynamic)")
    with pytest.raises(TfError, match="'odom' -> 'base_link' is both static and dynamic"):
        tree.add_static([StaticTransform("odom", "base_link", A)])
    with pytest.raises(TfError, match="closes a loop"):
        tree.add_static([StaticTransform("imu", "map", A)])
    with pytest.raises(TfError) as err:
        tree.lookup("map", "lidar")
    assert str(err.value) == ("tf: no transform 'map' <- 'lidar': frame 'lidar' is unknown "
                              "(frames: base_link, imu, map, odom)")
    tree.add_static([StaticTransform("gnss_origin", "antenna", A)])
    with pytest.raises(TfError, match="'map' <- 'antenna': the frames are not connected"):
        tree.lookup("map", "antenna")
    bad = B.copy()
    bad[:3, :3] *= 2.0
    with pytest.raises(TfError, match="'base_link' -> 'lidar' .static.: not a rigid"):
        tree.add_static([StaticTransform("base_link", "lidar", bad)])
    with pytest.raises(TfError, match="not finite"):
        tree.add_dynamic([StaticTransform("base_link", "lidar", np.full((4, 4), np.nan), T0)])
    with pytest.raises(TfError, match="to itself"):
        tree.add_static([StaticTransform("a", "/a", A)])
    with pytest.raises(TfError, match="stamps_ns must be a 1-D array of int ns"):
        tree.lookup_many("map", "imu", np.array([1.5]))
    assert issubclass(TfError, InputError)


def test_from_messages_takes_the_readers_records_and_passes_over_the_rest() -> None:
    messages = [
        ("/imu", ImuSample(T0, np.zeros(3), np.zeros(3))),
        ("/static", StaticTransform("base_link", "imu_link", C, T0)),
        ("/dyn", DecodeFailure(T0, "/dyn", S.TF_MESSAGE, "garbage")),
        ("/dyn", StaticTransform("odom", "base_link", yaw_T(0.0, (0.0, 0.0, 0.0)), T0)),
        ("/dyn", StaticTransform("odom", "base_link", yaw_T(90.0, (2.0, 4.0, 0.0)), T0 + S_NS)),
        ("/tf", StaticTransform("x", "y", A, T0)),  # not the topic named: passed over
    ]
    tree = TfTree.from_messages(messages, tf_static_topic="/static", tf_topic="/dyn")
    assert tree.frames() == ["base_link", "imu_link", "odom"]
    np.testing.assert_allclose(tree.lookup("odom", "imu_link", T0 + S_NS // 4),
                               yaw_T(22.5, (0.5, 1.0, 0.0)) @ C, atol=1e-12)
    static_only = TfTree.from_messages(messages, tf_static_topic="/static", tf_topic=None)
    assert static_only.frames() == ["base_link", "imu_link"]


def _tf_message(store, transforms: list[tuple[str, str, np.ndarray, int]]) -> bytes:
    msgs = []
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    TS = store.types["geometry_msgs/msg/TransformStamped"]
    Tr = store.types["geometry_msgs/msg/Transform"]
    V = store.types["geometry_msgs/msg/Vector3"]
    Q = store.types["geometry_msgs/msg/Quaternion"]
    for parent, child, T, stamp in transforms:
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        msgs.append(TS(header=Header(stamp=Time(sec=stamp // S_NS, nanosec=stamp % S_NS),
                                     frame_id=parent), child_frame_id=child,
                       transform=Tr(translation=V(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                                    rotation=Q(x=q[0], y=q[1], z=q[2], w=q[3]))))
    return bytes(store.serialize_cdr(store.types[S.TF_MESSAGE](transforms=msgs), S.TF_MESSAGE))


def test_from_log_reads_tf_static_and_tf_of_a_log_another_tool_wrote(tmp_path: Path) -> None:
    store = S.typestore()
    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        sid = w.register_schema(S.TF_MESSAGE, "ros2msg", S.ros2_msgdef(S.TF_MESSAGE).encode())
        static = w.register_channel("/tf_static", "cdr", sid)
        dyn = w.register_channel("/tf", "cdr", sid)
        w.add_message(static, T0, _tf_message(store, [("base_link", "imu_link", C, 0),
                                                      ("base_link", "cam_front_optical", D, 0)]),
                      T0)
        for k in range(3):
            stamp = T0 + k * S_NS // 2
            w.add_message(dyn, stamp, _tf_message(store, [
                ("odom", "base_link", yaw_T(45.0 * k, (1.0 * k, 2.0 * k, 0.0)), stamp)]), stamp)
        w.finish()
    tree = TfTree.from_log(LogReader(path))
    assert tree.frames() == ["base_link", "cam_front_optical", "imu_link", "odom"]
    np.testing.assert_allclose(tree.lookup("imu_link", "cam_front_optical"),
                               np.linalg.inv(C) @ D, atol=1e-9)
    np.testing.assert_allclose(tree.lookup("odom", "base_link", T0 + 3 * S_NS // 4),
                               yaw_T(67.5, (1.5, 3.0, 0.0)), atol=1e-9)
    # a tf topic the log lacks adds nothing
    assert TfTree.from_log(LogReader(path), tf_topic="/nope").frames() == [
        "base_link", "cam_front_optical", "imu_link"]
