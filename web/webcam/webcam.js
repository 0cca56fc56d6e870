// The exbody webcam page: camera -> JPEG over HTTP POST /frame -> 2D landmarks drawn over the video.
// One frame in flight at a time, at most config.max_fps a second. Everything is served by rgb_source.py.
"use strict";

const WIDTH = 640, HEIGHT = 480, JPEG_QUALITY = 0.8, MIN_VISIBILITY = 0.3;
const $ = (id) => document.getElementById(id);

function drawSkeleton(ctx, reply) {
  ctx.clearRect(0, 0, WIDTH, HEIGHT);
  const lm = reply.landmarks || [];
  if (!lm.length) return;
  const seen = (p) => p && p[2] >= MIN_VISIBILITY;
  ctx.lineWidth = 4;
  ctx.strokeStyle = "rgb(40, 220, 120)";
  for (const [a, b] of reply.edges || []) {
    if (!seen(lm[a]) || !seen(lm[b])) continue;
    ctx.beginPath();
    ctx.moveTo(lm[a][0] * WIDTH, lm[a][1] * HEIGHT);
    ctx.lineTo(lm[b][0] * WIDTH, lm[b][1] * HEIGHT);
    ctx.stroke();
  }
  ctx.fillStyle = "rgb(255, 200, 40)";
  for (const p of lm) {
    if (!seen(p)) continue;
    ctx.beginPath();
    ctx.arc(p[0] * WIDTH, p[1] * HEIGHT, 4, 0, 2 * Math.PI);
    ctx.fill();
  }
}

function showError(msg) {
  $("state").textContent = msg;
  $("state").className = "error";
}

async function main() {
  const config = await (await fetch("config.json")).json();
  if (config.viewer_url) {
    $("viewer").href = config.viewer_url;
    $("viewer").textContent = config.viewer_url;
  }
  let stream;
  try {
    stream = await navigator.mediaDevices.getUserMedia({ video: { width: WIDTH, height: HEIGHT }, audio: false });
  } catch (e) {
    showError(`camera error: ${e.name}: ${e.message}`);
    return;
  }
  const video = $("video");
  video.srcObject = stream;
  await video.play();
  const grab = document.createElement("canvas");
  grab.width = WIDTH;
  grab.height = HEIGHT;
  const gctx = grab.getContext("2d");
  const octx = $("overlay").getContext("2d");
  const period = 1000 / (config.max_fps || 15);
  let sent = 0, times = [];
  $("state").textContent = "camera on";
  for (;;) {
    const t0 = performance.now();
    if (video.readyState >= 2) {
      gctx.drawImage(video, 0, 0, WIDTH, HEIGHT);
      const blob = await new Promise((ok) => grab.toBlob(ok, "image/jpeg", JPEG_QUALITY));
      try {
        const r = await fetch("frame", { method: "POST", body: blob, headers: { "Content-Type": "image/jpeg" } });
        if (!r.ok) throw new Error(`HTTP ${r.status}`);
        const reply = await r.json();
        sent += 1;
        times.push(performance.now());
        times = times.filter((t) => t > performance.now() - 2000);
        drawSkeleton(octx, reply);
        $("state").textContent = reply.state;
        $("state").className = "";
        $("landmarks").textContent = reply.landmarks.length;
        $("landmarks").dataset.count = reply.landmarks.length;
        $("published").textContent = reply.published;
        $("sent").textContent = sent;
        $("fps").textContent = (times.length / 2).toFixed(1);
      } catch (e) {
        showError(`estimator unreachable: ${e.message}`);
      }
    }
    const wait = period - (performance.now() - t0);
    await new Promise((ok) => setTimeout(ok, Math.max(wait, 5)));
  }
}

main().catch((e) => showError(`error: ${e.message}`));
