// The parts of a multipart/x-mixed-replace (MJPEG) HTTP response, read from fetch()'s body
// (so the token goes in a header, not in the URL as an <img src> would need).

const MAX_BUFFER = 32 * 1024 * 1024;   // a part this large is not a camera frame
const CRLF2 = new Uint8Array([13, 10, 13, 10]);

function indexOf(buf, pat, from = 0) {
  const last = buf.length - pat.length;
  outer: for (let i = from; i <= last; i++) {
    if (buf[i] !== pat[0]) continue;
    for (let k = 1; k < pat.length; k++) if (buf[i + k] !== pat[k]) continue outer;
    return i;
  }
  return -1;
}

function concat(a, b) {
  const out = new Uint8Array(a.length + b.length);
  out.set(a, 0);
  out.set(b, a.length);
  return out;
}

/** Each part's body as a Blob of its Content-Type, until the stream ends; `break` closes it. */
export async function* parts(res) {
  const type = res.headers.get("content-type") || "";
  const m = /boundary="?([^";]+)"?/i.exec(type);
  if (!type.toLowerCase().startsWith("multipart/") || !m) throw new Error(`not an MJPEG stream (${type || "no type"})`);
  const sep = new TextEncoder().encode("--" + m[1]);
  const reader = res.body.getReader();
  let buf = new Uint8Array(0);
  const more = async () => {
    const { value, done } = await reader.read();
    if (done) return false;
    buf = concat(buf, value);
    if (buf.length > MAX_BUFFER) throw new Error("an MJPEG part larger than 32 MiB");
    return true;
  };
  try {
    for (;;) {
      // --boundary CRLF headers CRLF CRLF body [CRLF] --boundary ...
      let start, head;
      while ((start = indexOf(buf, sep)) < 0 || (head = indexOf(buf, CRLF2, start)) < 0) if (!(await more())) return;
      const headers = new TextDecoder().decode(buf.subarray(start + sep.length, head));
      const partType = (/content-type:\s*([^\r\n;]+)/i.exec(headers) || [])[1] || "image/jpeg";
      const length = parseInt((/content-length:\s*(\d+)/i.exec(headers) || [])[1], 10);
      const from = head + CRLF2.length;
      let to;
      if (Number.isFinite(length)) {
        while (buf.length < from + length) if (!(await more())) return;
        to = from + length;
      } else {   // no length: the body runs to the next boundary
        while ((to = indexOf(buf, sep, from)) < 0) if (!(await more())) return;
        if (buf[to - 2] === 13 && buf[to - 1] === 10) to -= 2;
      }
      const body = buf.slice(from, to);
      buf = buf.slice(to);
      yield new Blob([body], { type: partType.trim() });
    }
  } finally {
    reader.cancel().catch(() => {});
  }
}
