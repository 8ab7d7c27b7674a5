// A minimal TF buffer fed by /tf and /tf_static: the latest transform of every frame relative to its
// parent, composed on demand into a pose relative to the robot's base. (roslibjs' TFClient needs
// tf2_web_republisher, which a plain rosbridge does not have.)

import { Matrix4, Quaternion, Vector3 } from "three";

export interface TransformStamped {
  header: { frame_id: string };
  child_frame_id: string;
  transform: { translation: { x: number; y: number; z: number }; rotation: { x: number; y: number; z: number; w: number } };
}

const strip = (frame: string) => frame.replace(/^\//, "");

export class TfBuffer {
  private parents = new Map<string, { parent: string; matrix: Matrix4 }>();
  readonly root: string;

  constructor(root = "base_footprint") {
    this.root = root;
  }

  add(transforms: TransformStamped[]): void {
    for (const t of transforms) {
      const { translation: p, rotation: q } = t.transform;
      const matrix = new Matrix4().compose(new Vector3(p.x, p.y, p.z), new Quaternion(q.x, q.y, q.z, q.w), new Vector3(1, 1, 1));
      this.parents.set(strip(t.child_frame_id), { parent: strip(t.header.frame_id), matrix });
    }
  }

  /** The pose of `frame` in the root frame, or null while its chain is incomplete. */
  lookup(frame: string): Matrix4 | null {
    let current = strip(frame);
    const result = new Matrix4();
    for (let depth = 0; depth < 64; depth += 1) {
      if (current === this.root) return result;
      const link = this.parents.get(current);
      if (!link) return null;
      result.premultiply(link.matrix);
      current = link.parent;
    }
    return null;
  }

  position(frame: string): Vector3 | null {
    const m = this.lookup(frame);
    return m ? new Vector3().setFromMatrixPosition(m) : null;
  }
}
