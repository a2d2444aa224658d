"""The MIP parser, encoder and frame conversion: pure, bytes in and samples out (hw_bridge/imu_mip.py)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from bus.quaternion import from_matrix as matrix_to_quat
from bus.quaternion import multiply as quat_multiply
from bus.quaternion import to_matrix as quat_to_matrix
from hw_bridge.imu_common import STANDARD_GRAVITY
from hw_bridge.imu_mip import (
    MipAssembler,
    MipFrames,
    MipPacket,
    MipParser,
    decode_imu,
    encode_filter_quaternion,
    encode_imu_packet,
    encode_packet,
    fletcher16,
)

# MIP's "ping" command (set 0x01, one field 0x01 of no data): its checksum worked by hand,
# a = 75+65+01+02+02+01 = 0xE0 and b = Σ running a = 0x4C6 -> 0xC6, and as MicroStrain's manuals print it.
PING = bytes.fromhex("7565 0102 0201 e0c6")
# A 0x80 packet with the scaled accel (0, 0, -1) g of a level device, by hand: header 75 65 80 0E, field
# 0E 04 and three big-endian float32 (0.0, 0.0, -1.0 = BF800000); a = 697 mod 256 = 0xB9, b = 7477 mod 256 = 0x35.
LEVEL_ACCEL = bytes.fromhex("7565 800e 0e04 00000000 00000000 bf800000 b935")


def same_rotation(a: np.ndarray, b: np.ndarray, atol: float = 1e-6) -> bool:
    return abs(abs(float(np.dot(a, b))) - 1.0) < atol


def test_fletcher_checksum_matches_hand_computed_golden_packets():
    assert fletcher16(PING[:-2]) == 0xE0C6
    assert encode_packet(0x01, [(0x01, b"")]) == PING
    assert encode_packet(0x80, [(0x04, struct.pack(">3f", 0.0, 0.0, -1.0))]) == LEVEL_ACCEL


def test_golden_packets_parse_to_their_fields():
    parser = MipParser()
    packets = parser.feed(PING + LEVEL_ACCEL)
    assert packets == [MipPacket(0x01, ((0x01, b""),)), MipPacket(0x80, ((0x04, LEVEL_ACCEL[6:18]),))]
    np.testing.assert_array_equal(decode_imu(packets[1]).accel_g, [0.0, 0.0, -1.0])
    assert (parser.packets, parser.checksum_errors, parser.discarded_bytes) == (2, 0, 0)


def test_parser_resynchronises_after_garbage_and_counts_the_skipped_bytes():
    garbage = b"\x00\xff\x75\x12\x65hello\x75"   # a lone sync byte, a reversed pair, a sync byte before a packet
    parser = MipParser()
    packets = parser.feed(garbage + PING + b"trailing" + LEVEL_ACCEL)
    assert [p.descriptor_set for p in packets] == [0x01, 0x80]
    assert parser.discarded_bytes == len(garbage) + len(b"trailing")
    assert parser.checksum_errors == 0


def test_checksum_failure_is_counted_and_dropped_and_a_packet_inside_it_still_found():
    bad = bytearray(LEVEL_ACCEL)
    bad[10] ^= 0x01
    parser = MipParser()
    assert parser.feed(bytes(bad) + PING) == [MipPacket(0x01, ((0x01, b""),))]
    assert parser.checksum_errors == 1 and "checksum" in parser.last_error
    # A corrupt header whose length swallows the next packet: the rescan finds the packet within it.
    swallowing = bytes.fromhex("7565 8008") + PING
    parser = MipParser()
    got = parser.feed(swallowing + b"\x00\x00")
    assert got == [MipPacket(0x01, ((0x01, b""),))] and parser.checksum_errors == 1


def test_partial_packets_are_buffered_across_feeds_byte_by_byte():
    stream = PING + encode_imu_packet(np.array([0.1, 0.2, -0.9]), np.array([0.01, 0.02, 0.03]), np.array([1, 0, 0, 0]))
    parser = MipParser()
    packets = [p for byte in stream for p in parser.feed(bytes([byte]))]
    assert [p.descriptor_set for p in packets] == [0x01, 0x80]
    data = decode_imu(packets[1])
    np.testing.assert_allclose(data.accel_g, [0.1, 0.2, -0.9], rtol=1e-7)
    np.testing.assert_allclose(data.gyro, [0.01, 0.02, 0.03], rtol=1e-7)
    assert parser.discarded_bytes == 0


def test_fields_that_do_not_tile_the_payload_are_malformed_not_raised():
    body = bytes.fromhex("7565 8004 0904 0000")   # a field claiming 9 bytes in a 4-byte payload
    packet = body + fletcher16(body).to_bytes(2, "big")
    parser = MipParser()
    assert parser.feed(packet + PING) == [MipPacket(0x01, ((0x01, b""),))]
    assert parser.malformed == 1 and parser.checksum_errors == 0


def test_a_known_field_of_the_wrong_length_is_counted_by_the_assembler():
    short_gyro = encode_packet(0x80, [(0x04, struct.pack(">3f", 0, 0, -1)), (0x05, struct.pack(">2f", 0, 0))])
    assembler = MipAssembler(MipFrames())
    (packet,) = MipParser().feed(short_gyro)
    assert assembler.packet(packet, 1.0) is None
    assert assembler.malformed == 1 and "scaled gyro" in assembler.last_error


def test_level_device_in_default_mounting_reads_identity_and_plus_g_up():
    (packet,) = MipParser().feed(encode_imu_packet(np.array([0.0, 0.0, -1.0]), np.zeros(3), np.array([1, 0, 0, 0])))
    t, quat, gyro, accel = MipAssembler(MipFrames()).packet(packet, 3.5)
    assert t == 3.5
    assert same_rotation(quat, np.array([1.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(accel, [0.0, 0.0, STANDARD_GRAVITY], atol=1e-9)
    np.testing.assert_array_equal(gyro, np.zeros(3))


def test_frames_turn_ned_and_frd_into_z_up_and_flu():
    frames = MipFrames()
    # Nose up 0.2 rad (a positive pitch about the device's y, which points right): about locokit's base y,
    # which points left, nose up is negative. A yaw to the right (about NED down) is negative about z up.
    nose_up = np.array([math.cos(0.1), 0.0, math.sin(0.1), 0.0])
    quat, gyro, accel = frames.to_project(nose_up, np.array([0.1, 0.2, 0.3]), np.array([0.5, 0.0, -1.0]))
    assert same_rotation(quat, np.array([math.cos(0.1), 0.0, -math.sin(0.1), 0.0]))
    assert (quat_to_matrix(quat) @ [1.0, 0.0, 0.0])[2] > 0   # the nose points up in the z-up world
    np.testing.assert_allclose(gyro, [0.1, -0.2, -0.3])
    np.testing.assert_allclose(accel, np.array([0.5, 0.0, 1.0]) * STANDARD_GRAVITY)
    yaw_right = np.array([math.cos(0.25), 0.0, 0.0, math.sin(0.25)])
    quat, _, _ = frames.to_project(yaw_right, np.zeros(3), np.zeros(3))
    assert same_rotation(quat, np.array([math.cos(0.25), 0.0, 0.0, -math.sin(0.25)]))


def test_mounting_rotation_is_applied_and_round_trips():
    # The device lies turned a quarter turn: its x arrow points to the base's left, its z down, so its y
    # (z × x) points forward. The columns of R are the device's axes in the base frame.
    base_from_sensor = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    frames = MipFrames(base_from_sensor)
    _, gyro, accel = frames.to_project(np.array([1.0, 0, 0, 0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0]))
    np.testing.assert_allclose(gyro, [0.0, 1.0, 0.0], atol=1e-12)   # about the device's x = about base y
    np.testing.assert_allclose(accel, [0.0, 0.0, STANDARD_GRAVITY], atol=1e-12)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, a = rng.normal(size=3), rng.normal(size=3)
        back = frames.to_project(*frames.to_mip(q, w, a))
        assert same_rotation(back[0], q, 1e-12)
        np.testing.assert_allclose(back[1], w, atol=1e-12)
        np.testing.assert_allclose(back[2], a, atol=1e-12)
    # The quaternion and the vectors agree: gravity seen through the output quaternion is the accel.
    tilt = matrix_to_quat(quat_to_matrix(np.array([math.cos(0.2), math.sin(0.2), 0, 0])))
    q_mip, w_s, a_g = frames.to_mip(tilt, np.zeros(3), quat_to_matrix(tilt).T @ [0, 0, STANDARD_GRAVITY])
    q_out, _, a_out = frames.to_project(q_mip, w_s, a_g)
    np.testing.assert_allclose(quat_to_matrix(q_out) @ a_out, [0, 0, STANDARD_GRAVITY], atol=1e-9)


@pytest.mark.parametrize("bad", [np.eye(3) * 2, np.diag([1.0, 1.0, -1.0]), np.full((3, 3), np.nan)])
def test_a_mounting_that_is_not_a_rotation_is_refused(bad):
    with pytest.raises(ValueError, match="base_from_sensor"):
        MipFrames(bad)


def test_filter_quaternion_is_used_and_an_invalid_one_ignored():
    assembler = MipAssembler(MipFrames())
    parser = MipParser()
    accel_gyro = encode_imu_packet(np.array([0.0, 0.0, -1.0]), np.zeros(3))
    assert assembler.packet(parser.feed(accel_gyro)[0], 1.0) is None           # no quaternion yet
    assert assembler.packet(parser.feed(encode_filter_quaternion(np.array([1, 0, 0, 0]), valid=False))[0], 1.0) is None
    assert assembler.quat_invalid == 1 and "flagged invalid" in assembler.last_error
    assembler.packet(parser.feed(encode_filter_quaternion(np.array([1, 0, 0, 0])))[0], 1.01)
    t, quat, _, _ = assembler.packet(parser.feed(accel_gyro)[0], 1.02)
    assert t == 1.01 and same_rotation(quat, np.array([1.0, 0, 0, 0]))
    # The quaternion stops coming: the reading's time stays at its last arrival, so it goes stale.
    assert assembler.packet(parser.feed(accel_gyro)[0], 5.0)[0] == 1.01


def test_a_quaternion_that_is_not_a_rotation_is_dropped_and_nan_passed_on():
    assembler = MipAssembler(MipFrames())
    parser = MipParser()
    packet = parser.feed(encode_imu_packet(np.zeros(3), np.zeros(3), np.array([0.5, 0.0, 0.0, 0.0])))[0]
    assert assembler.packet(packet, 1.0) is None and assembler.malformed == 1 and "norm" in assembler.last_error
    packet = parser.feed(encode_imu_packet(np.array([0, 0, np.nan]), np.zeros(3), np.array([1.0, 0, 0, 0])))[0]
    reading = assembler.packet(packet, 2.0)
    assert reading is not None and np.isnan(reading[3][2]) and assembler.nonfinite == 1


def test_quaternion_helpers_agree():
    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    assert same_rotation(matrix_to_quat(quat_to_matrix(q)), q, 1e-12)
    np.testing.assert_allclose(quat_to_matrix(quat_multiply(q, q)), quat_to_matrix(q) @ quat_to_matrix(q), atol=1e-12)
    for r in (np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])):
        np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(r)), r, atol=1e-12)
