// Rotation helpers for the console: R = Rz(α)·Ry(β)·Rx(γ) as in the readouts and on the wire.

/** The 3×3 matrix (row-major arrays) of rpy = [α, β, γ]. */
export function rpyToMat([a, b, g]) {
  const [ca, sa, cb, sb, cg, sg] = [Math.cos(a), Math.sin(a), Math.cos(b), Math.sin(b), Math.cos(g), Math.sin(g)];
  return [
    [ca * cb, ca * sb * sg - sa * cg, ca * sb * cg + sa * sg],
    [sa * cb, sa * sb * sg + ca * cg, sa * sb * cg - ca * sg],
    [-sb, cb * sg, cb * cg],
  ];
}

/** rpy = [α, β, γ] of a rotation matrix (β in [-π/2, π/2]). */
export function matToRpy(r) {
  const b = Math.atan2(-r[2][0], Math.hypot(r[0][0], r[1][0]));
  if (Math.abs(Math.cos(b)) < 1e-9) {
    // Gimbal lock: put all of the turn about z into α.
    return [Math.atan2(-r[0][1], r[1][1]), b, 0];
  }
  return [Math.atan2(r[1][0], r[0][0]), b, Math.atan2(r[2][1], r[2][2])];
}

export function matMul(a, b) {
  return a.map((row, i) => [0, 1, 2].map((j) => row[0] * b[0][j] + row[1] * b[1][j] + row[2] * b[2][j]));
}

/** Rotation by `angle` about the unit axis x (0), y (1) or z (2). */
export function axisRot(axis, angle) {
  const c = Math.cos(angle);
  const s = Math.sin(angle);
  if (axis === 0) return [[1, 0, 0], [0, c, -s], [0, s, c]];
  if (axis === 1) return [[c, 0, s], [0, 1, 0], [-s, 0, c]];
  return [[c, -s, 0], [s, c, 0], [0, 0, 1]];
}

/**
 * The pose `pose` ({position, rpy}) stepped by `delta` (m or rad) along `axis` 0–5 (x, y, z, rx, ry, rz)
 * of the base frame (`frame` "base") or the tool frame ("tool").
 */
export function stepPose(pose, frame, axis, delta) {
  const r = rpyToMat(pose.rpy);
  const p = [...pose.position];
  if (axis < 3) {
    if (frame === 'tool') {
      for (let i = 0; i < 3; i++) p[i] += r[i][axis] * delta;
    } else {
      p[axis] += delta;
    }
    return { position: p, rpy: [...pose.rpy] };
  }
  const turn = axisRot(axis - 3, delta);
  const rNew = frame === 'tool' ? matMul(r, turn) : matMul(turn, r);
  return { position: p, rpy: matToRpy(rNew) };
}
