// Fleet mode (`pantilt fleet`): every head on an MQTT broker, ids <site>:<head>. Each head shows its
// site and whether its host is online (the host's last will says offline); the camera, calibration
// and diagnostics stay on the hosts' own dashboards, all but re-registering (several hosts at once).

import { h, $, bus, state } from "./state.js";

const NO_CAMERA = "camera images stay on each host: open its own dashboard";
let on = false;

/** Head fields only the fleet sends; the head list re-renders when they change. */
export const FLEET_KEYS = ["site", "available", "availability"];

/** The site and availability pills of a head in the list (none outside fleet mode). */
export function fleetTags(head) {
  if (!head.site) return [];
  const avail = head.availability || (head.available ? "online" : "offline");
  return [
    h("span", { class: "pill site", title: "site: the host's [mqtt].site" }, head.site),
    h("span", { class: "pill avail " + (avail === "online" ? "ok" : "bad"),
      title: avail === "online" ? "its host is online on the broker" : "its host is not on the broker: the state shown is the last it published" }, avail),
  ];
}

/** The page as the fleet front: title, and only the operate tab (the rest lives on the hosts). */
export function fleetMode() {
  if (on) return;
  on = true;
  state.fleet = true;
  document.body.classList.add("fleet");
  document.title = "pantilt · fleet";
  const small = document.querySelector(".brand small");
  if (small) small.textContent = "fleet";
  document.querySelectorAll('#tabs [data-tab="calibration"], #tabs [data-tab="diagnostics"]').forEach((b) => {
    b.hidden = true;
  });
  // a track reads the host's own camera frames: the Follow panel lives on each host's dashboard
  const track = $("track-card");
  if (track) track.hidden = true;
  // re-register on heads of several hosts: the front forwards each site its heads
  const register = $("register-card"), handoff = $("handoff-card");
  if (register && handoff) handoff.after(register);
  const live = $("cam-live");
  if (live) live.checked = false;   // images stay on the hosts
  const say = () => { const empty = $("camera-empty"); if (empty) { empty.hidden = false; empty.textContent = NO_CAMERA; } };
  say();
  bus.on("select", say);   // after the camera's own "loading…"
  bus.emit("fleet");       // the hand-off takes numbers instead of clicks on images
}
