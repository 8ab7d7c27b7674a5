// The workspace table: its top height and the six placement sections, two rows of three, in the robot's
// base frame (base_footprint). 1–3 are nearest the robot, from its left (+y) to its right; 4–6 behind.
// These match the simulated PR2's table (robot_bridge/sim/scene.py); a real robot's cell sets its own.

export const TABLE = { topZ: 0.55, xNear: 0.37, depth: 0.5, width: 1.2, centreY: 0 };

export interface Section {
  number: number;
  x: [number, number];
  y: [number, number];
}

export function tableSections(): Section[] {
  const rowDepth = TABLE.depth / 2;
  const columnWidth = TABLE.width / 3;
  const yLeft = TABLE.centreY + TABLE.width / 2;
  const sections: Section[] = [];
  for (let row = 0; row < 2; row += 1) {
    for (let column = 0; column < 3; column += 1) {
      sections.push({
        number: row * 3 + column + 1,
        x: [TABLE.xNear + row * rowDepth, TABLE.xNear + (row + 1) * rowDepth],
        y: [yLeft - (column + 1) * columnWidth, yLeft - column * columnWidth],
      });
    }
  }
  return sections;
}

export const SECTION_NAMES = ["front left", "front middle", "front right", "back left", "back middle", "back right"];
