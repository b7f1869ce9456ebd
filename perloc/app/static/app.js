// perloc serve: drop photos, see where they were taken. Plain JavaScript, no build step.
"use strict";

(function () {
  const token = new URLSearchParams(location.search).get("token");
  const headers = token ? { Authorization: "Bearer " + token } : {};
  const map = L.map("map", { zoomSnap: 0.25, attributionControl: false });
  map.setView([0, 0], 2);
  const answersLayer = L.layerGroup().addTo(map);
  const highlight = L.layerGroup().addTo(map);
  let answered = 0;

  function error(text) {
    const p = document.createElement("p");
    p.textContent = text;
    document.getElementById("errors").appendChild(p);
  }

  function status(text) {
    document.getElementById("status").textContent = text;
  }

  async function getJSON(url) {
    const reply = await fetch(url, { headers: headers });
    const body = await reply.json().catch(() => ({}));
    if (!reply.ok) throw new Error(body.error || reply.status + " " + reply.statusText);
    return body;
  }

  async function loadModel() {
    try {
      const m = await getJSON("/api/model");
      document.getElementById("model").textContent =
        m.encoding.toUpperCase() + " model of " + m.images + " database views, " +
        m.calibration + " calibration" + (m.confidence ? ", calibrated probability" :
        ", no confidence map (probabilities unavailable)");
      if (m.area) {
        map.fitBounds([[m.area.south, m.area.west], [m.area.north, m.area.east]],
                      { padding: [20, 20] });
      }
      const streets = await getJSON("/api/streets.geojson");
      L.geoJSON(streets, { style: { color: "#999", weight: 3 } }).addTo(map);
      const panoramas = await getJSON("/api/panoramas.geojson");
      L.geoJSON(panoramas, {
        pointToLayer: (f, ll) => L.circleMarker(ll, { radius: 2, color: "#6c757d", weight: 1 }),
      }).addTo(map);
      document.body.dataset.mapReady = "1";
    } catch (e) {
      error("Could not load the model's description: " + e.message);
    }
  }

  // a point `metres` away from (lat, lng) towards `heading` degrees (small distances)
  function ahead(lat, lng, heading, metres) {
    const r = heading * Math.PI / 180;
    const dLat = metres * Math.cos(r) / 111320;
    const dLng = metres * Math.sin(r) / (111320 * Math.cos(lat * Math.PI / 180));
    return [lat + dLat, lng + dLng];
  }

  function drawMatches(canvas, image, matches) {
    const scale = Math.min(1, 320 / image.width);
    canvas.width = Math.round(image.width * scale);
    canvas.height = Math.round(image.height * scale);
    const ctx = canvas.getContext("2d");
    ctx.drawImage(image, 0, 0, canvas.width, canvas.height);
    ctx.fillStyle = "#19ff6a";
    for (const [x, y] of (matches && matches.query) || []) {
      ctx.beginPath();
      ctx.arc(x * scale, y * scale, 2.5, 0, 2 * Math.PI);
      ctx.fill();
    }
  }

  function show(file, answer) {
    const card = document.createElement("article");
    card.className = "answer " + answer.verdict;
    const h = document.createElement("h2");
    h.textContent = file.name;
    card.appendChild(h);
    const p = document.createElement("p");
    const prob = answer.probability === null ? "no probability" :
      "probability " + answer.probability.toFixed(2);
    // a heading is null where the dataset has no depth; lat/lng where the world has no
    // geography (frames of a sequence): then x, y in its units
    const heading = answer.heading === null ? "" : ", heading " + answer.heading.toFixed(0) + "°";
    if (answer.lat !== null) {
      p.textContent = answer.verdict + " (" + prob + "): " + answer.lat.toFixed(6) + ", " +
        answer.lng.toFixed(6) + heading + ", ±" + answer.error_radius.toFixed(1) + " m";
      const marker = L.marker([answer.lat, answer.lng], { title: file.name })
        .bindPopup(file.name + ": " + answer.verdict + ", " + prob);
      answersLayer.addLayer(marker);
      answersLayer.addLayer(L.circle([answer.lat, answer.lng],
        { radius: answer.error_radius, color: answer.verdict === "known" ? "#0a58ca" : "#c80" }));
      if (answer.heading !== null) {
        answersLayer.addLayer(L.polyline([[answer.lat, answer.lng],
          ahead(answer.lat, answer.lng, answer.heading, Math.max(8, 2 * answer.error_radius))],
          { color: "#0a58ca", weight: 3 }));
      }
      map.panTo([answer.lat, answer.lng]);
    } else if (answer.x !== null && answer.x !== undefined) {
      p.textContent = answer.verdict + " (" + prob + "): x " + answer.x + ", y " + answer.y +
        " " + answer.units + heading + ", ±" + answer.error_radius.toFixed(1) + " " +
        answer.units + " (" + answer.best_view + ")";
    } else {
      p.textContent = "unknown (" + prob + "): " + answer.reason;
    }
    p.className = "verdict";
    card.appendChild(p);
    const canvas = document.createElement("canvas");
    canvas.setAttribute("aria-label", "the photo with its verified matches");
    const image = new Image();
    image.onload = () => drawMatches(canvas, image, answer.matches);
    image.src = URL.createObjectURL(file);
    card.appendChild(canvas);
    const thumbs = document.createElement("div");
    thumbs.className = "thumbs";
    for (const view of answer.top) {
      const b = document.createElement("button");
      b.type = "button";
      b.className = view.inliers ? "verified" : "";
      b.title = view.image;
      const img = document.createElement("img");
      img.alt = "database view " + view.rank + ": " + view.image;
      img.src = "/api/thumbnail/" + view.index + (token ? "?token=" + token : "");
      img.className = "thumb";
      b.appendChild(img);
      const caption = document.createElement("span");
      caption.textContent = "#" + view.rank + (view.score !== null ? " s=" +
        view.score.toFixed(2) : "") + (view.inliers ? " " + view.inliers + " inliers" : "");
      b.appendChild(caption);
      b.addEventListener("click", () => {
        highlight.clearLayers();
        thumbs.querySelectorAll("button").forEach((x) => x.classList.remove("active"));
        b.classList.add("active");
        if (view.lat !== null) {
          highlight.addLayer(L.circleMarker([view.lat, view.lng],
            { radius: 8, color: "#d63384", weight: 3 }).bindTooltip(view.image).openTooltip());
          map.panTo([view.lat, view.lng]);
        }
      });
      thumbs.appendChild(b);
    }
    card.appendChild(thumbs);
    document.getElementById("answers").prepend(card);
    answered += 1;
    document.body.dataset.answers = String(answered);
  }

  async function localize(files) {
    for (const [i, file] of Array.from(files).entries()) {
      status("localizing " + file.name + " (" + (i + 1) + " of " + files.length + ")…");
      const form = new FormData();
      form.append("image", file, file.name);
      try {
        const reply = await fetch("/api/localize", { method: "POST", body: form, headers: headers });
        const body = await reply.json().catch(() => ({ error: reply.statusText }));
        if (!reply.ok) throw new Error(body.error || String(reply.status));
        show(file, body);
      } catch (e) {
        error(file.name + ": " + e.message);
      }
    }
    status("");
  }

  const input = document.getElementById("photos");
  const drop = document.getElementById("drop");
  input.addEventListener("change", () => { if (input.files.length) localize(input.files); });
  drop.addEventListener("keydown", (e) => {
    if (e.key === "Enter" || e.key === " ") { e.preventDefault(); input.click(); }
  });
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    if (e.dataTransfer.files.length) localize(e.dataTransfer.files);
  });
  loadModel();
})();
