// Vehicle colours by flight state (docs/console.md: the flight state machine's states).
export const PHASE_COLOURS = Object.freeze({
  connecting: "#9aa0a6",
  preflight: "#9aa0a6",
  arming: "#9575cd",
  taking_off: "#4fc3f7",
  entering: "#26a69a",
  flocking: "#2e9d46",
  stale: "#f9a825",
  rejoining: "#c0ca33",
  holding: "#ef6c00",
  landing: "#8e24aa",
  returning: "#1e6fd9",
  landed: "#546e7a",
  failed: "#d32f2f",
  lost: "#ad1457",
  cancelled: "#757575",
  // replay without recorded phases
  active: "#2e9d46",
  inactive: "#9aa0a6",
});

export const UNKNOWN_COLOUR = "#607d8b";

export function phaseColour(phase) {
  return PHASE_COLOURS[phase] || UNKNOWN_COLOUR;
}
