// The exbody VR page: an immersive-vr WebXR session in the local-floor reference space; on
// every XR frame the head pose, both grip poses and both thumbsticks go as one JSON message
// over a WebSocket to vr_source.py (which serves this page), which publishes them on zenoh.
// The WebSocket reconnects with backoff (a bridge restart); the session keeps running meanwhile.
"use strict";

const RECONNECT_MIN_MS = 250;
const RECONNECT_MAX_MS = 5000;
const MAX_BUFFERED_BYTES = 256 * 1024; // a stalled socket: frames are skipped, not queued
const $ = (id) => document.getElementById(id);

const st = {
  config: {},
  ws: null,
  backoffMs: RECONNECT_MIN_MS,
  session: null,
  refSpace: null,
  gl: null,
  sessionState: "none", // none | ready | running | ended | failed | unavailable
  seq: 0,
  sent: 0,
  unsent: 0, // frames made while the bridge was unreachable
  noPose: 0,
  frameTimes: [],
  rttMs: null,
  tracked: "-",
};

function show(id, text, state, cls) {
  const el = $(id);
  el.textContent = text;
  if (state !== undefined) el.dataset.state = state;
  el.className = cls || "";
}

function showError(msg) {
  $("error").textContent = `${new Date().toLocaleTimeString()}: ${msg}`;
  console.warn(msg);
}

// ------------------------------------------------------------------------------------------
// The bridge's WebSocket
// ------------------------------------------------------------------------------------------

function wsUrl() {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  return `${scheme}//${location.host}${st.config.ws_path || "/ws"}`;
}

function send(msg) {
  const ws = st.ws;
  if (!ws || ws.readyState !== WebSocket.OPEN || ws.bufferedAmount > MAX_BUFFERED_BYTES) return false;
  ws.send(JSON.stringify(msg));
  return true;
}

function connect() {
  let ws;
  try {
    ws = new WebSocket(wsUrl());
  } catch (e) {
    showError(`WebSocket: ${e.message}`);
    scheduleReconnect();
    return;
  }
  st.ws = ws;
  show("ws", "connecting", "connecting");
  ws.onopen = () => {
    st.backoffMs = RECONNECT_MIN_MS;
    show("ws", "connected", "connected", "ok");
    send({ type: "hello", session: st.sessionState, unsent: st.unsent, user_agent: navigator.userAgent });
  };
  ws.onmessage = (ev) => {
    let m;
    try {
      m = JSON.parse(ev.data);
    } catch {
      return;
    }
    if (m.type === "ack" && typeof m.sent_ms === "number") {
      const rtt = performance.now() - m.sent_ms;
      st.rttMs = st.rttMs === null ? rtt : 0.7 * st.rttMs + 0.3 * rtt;
    } else if (m.type === "status") {
      show("ws", m.active === false ? "connected (another page is sending)" : "connected", "connected", "ok");
    } else if (m.type === "error") {
      showError(`bridge: ${m.detail}`);
    }
  };
  ws.onerror = () => {}; // onclose follows with the code
  ws.onclose = (ev) => {
    if (st.ws !== ws) return;
    st.ws = null;
    const wait = st.backoffMs * (1 + 0.2 * Math.random());
    st.backoffMs = Math.min(2 * st.backoffMs, RECONNECT_MAX_MS);
    show("ws", `disconnected (code ${ev.code}), retrying in ${(wait / 1000).toFixed(1)} s`, "disconnected", "error");
    setTimeout(connect, wait);
  };
}

function scheduleReconnect() {
  const wait = st.backoffMs;
  st.backoffMs = Math.min(2 * st.backoffMs, RECONNECT_MAX_MS);
  setTimeout(connect, wait);
}

// ------------------------------------------------------------------------------------------
// The XR session
// ------------------------------------------------------------------------------------------

function setSession(state, text, cls) {
  st.sessionState = state;
  show("session", text, state, cls);
}

async function checkSupport() {
  if (!window.isSecureContext) {
    setSession("unavailable", "WebXR needs a secure context: open this page on localhost, or over https " +
      "(vr_source.py --cert/--key) from another machine", "error");
    return;
  }
  if (!navigator.xr) {
    setSession("unavailable", "this browser has no WebXR (navigator.xr is missing)", "error");
    return;
  }
  let ok = false;
  try {
    ok = await navigator.xr.isSessionSupported("immersive-vr");
  } catch (e) {
    setSession("unavailable", `immersive-vr support could not be checked: ${e.name}: ${e.message}`, "error");
    return;
  }
  if (!ok) {
    setSession("unavailable", "this browser or headset does not support immersive-vr sessions", "error");
    return;
  }
  setSession("ready", "ready: press Enter VR");
  $("enter").disabled = false;
}

async function enterVR() {
  $("enter").disabled = true;
  let session;
  try {
    session = await navigator.xr.requestSession("immersive-vr", { requiredFeatures: ["local-floor"] });
  } catch (e) {
    const msg = `no immersive-vr session with the local-floor reference space (${e.name}: ${e.message}); ` +
      "this page needs local-floor (poses above the floor at y = 0) and has no fallback";
    setSession("failed", msg, "error");
    showError(msg);
    $("enter").disabled = false;
    return;
  }
  st.session = session;
  session.addEventListener("end", () => onSessionEnd(session));
  try {
    const canvas = document.createElement("canvas");
    const gl = canvas.getContext("webgl2", { xrCompatible: true }) || canvas.getContext("webgl", { xrCompatible: true });
    if (!gl) throw new Error("no WebGL context for the XR layer");
    if (gl.makeXRCompatible) await gl.makeXRCompatible();
    session.updateRenderState({ baseLayer: new XRWebGLLayer(session, gl) });
    st.gl = gl;
    st.refSpace = await session.requestReferenceSpace("local-floor");
  } catch (e) {
    const msg = `XR session setup failed: ${e.name}: ${e.message}`;
    showError(msg);
    st.endReason = msg;
    session.end().catch(() => {});
    return;
  }
  st.endReason = null;
  setSession("running", "running (immersive-vr, local-floor)", "ok");
  send({ type: "session", state: "started", detail: `immersive-vr, local-floor, ${session.frameRate || "?"} Hz` });
  session.requestAnimationFrame(onXRFrame);
}

function onSessionEnd(session) {
  if (st.session !== session) return;
  st.session = null;
  st.refSpace = null;
  const detail = st.endReason || "the XR session ended";
  setSession("ended", `ended: ${detail}`, "error");
  send({ type: "session", state: "ended", detail });
  $("enter").textContent = "Enter VR again";
  $("enter").disabled = false;
}

function pose(transform) {
  const p = transform.position, q = transform.orientation;
  return { pos: [p.x, p.y, p.z], quat_xyzw: [q.x, q.y, q.z, q.w] };
}

function onXRFrame(time, frame) {
  const session = frame.session;
  if (session !== st.session) return;
  session.requestAnimationFrame(onXRFrame);
  const gl = st.gl, layer = session.renderState.baseLayer;
  if (gl && layer) {
    gl.bindFramebuffer(gl.FRAMEBUFFER, layer.framebuffer);
    gl.clearColor(0.07, 0.07, 0.1, 1.0);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  }
  const now = performance.now();
  st.frameTimes.push(now);
  const viewer = st.refSpace && frame.getViewerPose(st.refSpace);
  if (!viewer) {
    st.noPose += 1;
    st.tracked = "head not tracked";
    return;
  }
  const msg = {
    type: "frame", seq: ++st.seq, sent_ms: now, age_ms: Math.max(0, now - time),
    head: pose(viewer.transform), left: null, right: null, left_stick: [0, 0], right_stick: [0, 0],
  };
  for (const src of session.inputSources) {
    const hand = src.handedness;
    if (hand !== "left" && hand !== "right") continue;
    if (src.gripSpace) {
      const p = frame.getPose(src.gripSpace, st.refSpace);
      if (p) msg[hand] = pose(p.transform);
    }
    const axes = src.gamepad ? src.gamepad.axes : null;
    if (axes && axes.length >= 4) msg[`${hand}_stick`] = [axes[2], axes[3]];
  }
  st.tracked = ["head", msg.left && "left", msg.right && "right"].filter(Boolean).join(", ");
  if (send(msg)) st.sent += 1;
  else st.unsent += 1;
}

function refreshHud() {
  const now = performance.now();
  st.frameTimes = st.frameTimes.filter((t) => t > now - 1000);
  $("fps").textContent = st.session ? String(st.frameTimes.length) : "-";
  $("sent").textContent = String(st.sent);
  $("sent").dataset.count = String(st.sent);
  $("unsent").textContent = st.unsent ? `(${st.unsent} made while the bridge was unreachable)` : "";
  $("unsent").dataset.count = String(st.unsent);
  $("rtt").textContent = st.rttMs === null ? "-" : `${st.rttMs.toFixed(1)} ms`;
  $("tracking").textContent = st.session ? st.tracked : "-";
}

async function main() {
  try {
    st.config = await (await fetch("config.json")).json();
  } catch (e) {
    showError(`config.json: ${e.message}`);
  }
  if (st.config.viewer_url) {
    $("viewer").href = st.config.viewer_url;
    $("viewer").textContent = st.config.viewer_url;
  }
  $("enter").addEventListener("click", () => enterVR().catch((e) => showError(`Enter VR: ${e.message}`)));
  setInterval(refreshHud, 250);
  connect();
  await checkSupport();
}

main().catch((e) => showError(`error: ${e.message}`));
