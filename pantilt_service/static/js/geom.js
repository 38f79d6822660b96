// The head model of calibration/model.py, just enough of it for drawing frames (the depth of a
// clicked pixel is the service's to find, through the lens distortion): 4x4 matrices as nested
// arrays, radians and metres.

export const DEG = Math.PI / 180;

export function matmul(A, B) {
  return A.map((row) => B[0].map((_, j) => row.reduce((s, a, k) => s + a * B[k][j], 0)));
}

export function apply(T, p) {
  return [0, 1, 2].map((i) => T[i][0] * p[0] + T[i][1] * p[1] + T[i][2] * p[2] + T[i][3]);
}

export function rotate(T, v) {
  return [0, 1, 2].map((i) => T[i][0] * v[0] + T[i][1] * v[1] + T[i][2] * v[2]);
}

function Rz(a) { const c = Math.cos(a), s = Math.sin(a); return [[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]; }

/** Rotation about unit axis u by angle a (Rodrigues), as a 4x4. */
function Raxis(u, a) {
  const [x, y, z] = u, c = Math.cos(a), s = Math.sin(a), C = 1 - c;
  return [
    [c + x * x * C, x * y * C - z * s, x * z * C + y * s, 0],
    [y * x * C + z * s, c + y * y * C, y * z * C - x * s, 0],
    [z * x * C - y * s, z * y * C + x * s, c + z * z * C, 0],
    [0, 0, 0, 1]];
}

/** T4(beta): tilt frame to pan frame with the extended axis (offset d along y, skew s). */
export function T_pan_tilt(tilt, d = 0, s = 0) {
  const R = Raxis([Math.cos(s), 0, Math.sin(s)], tilt);
  const p = [0, d, 0], Rp = rotate(R, p);
  R[0][3] = p[0] - Rp[0]; R[1][3] = p[1] - Rp[1]; R[2][3] = p[2] - Rp[2];
  return R;
}

export function T_base_tilt(pan, tilt, d = 0, s = 0) { return matmul(Rz(pan), T_pan_tilt(tilt, d, s)); }

/** Joint angles (radians) from step counts through a section-4 calibration. */
export function anglesFromSteps(cal, panSteps, tiltSteps) {
  return [cal.pan.scale * panSteps + (cal.pan.offset || 0), cal.tilt.scale * tiltSteps + (cal.tilt.offset || 0)];
}

/** Camera to base at a pose, from a section-4 calibration. */
export function T_base_cam(cal, pan, tilt) {
  return matmul(T_base_tilt(pan, tilt, cal.tilt_axis_offset || 0, cal.tilt_axis_skew || 0), cal.T_tilt_cam);
}

/** Rotation vector (radians) of the rotation part of T, as in cv2.Rodrigues. */
export function rotvecFromT(T) {
  const tr = T[0][0] + T[1][1] + T[2][2];
  const c = Math.max(-1, Math.min(1, (tr - 1) / 2));
  const a = Math.acos(c);
  const w = [T[2][1] - T[1][2], T[0][2] - T[2][0], T[1][0] - T[0][1]];
  const s = Math.hypot(...w);
  if (s > 1e-6) return w.map((x) => (x / s) * a);
  if (a < 1e-6) return [0, 0, 0];
  // near 180 degrees: the axis from the largest diagonal of (R + I) / 2
  const i = [0, 1, 2].reduce((m, k) => (T[k][k] > T[m][m] ? k : m), 0);
  const col = [0, 1, 2].map((k) => (T[k][i] + (k === i ? 1 : 0)) / 2);
  const n = Math.hypot(...col);
  return col.map((x) => (x / n) * a);
}
