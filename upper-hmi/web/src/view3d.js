// The 3D view: the arm from its URDF (urdf-loader on three.js), a ghost of a move's target,
// the flange frame and the simulator's obstacles; orbit, pan and zoom with the mouse or touch.
//
// The kinematics crate's URDF carries frames, joints and inertials but no <visual> meshes, so
// the view draws each link as a tube from its frame to the next joint and each joint as a
// housing along its axis. Rendering happens only when something changed, at most 30 times a
// second, so a software-rendered browser on the control machine costs little.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import URDFLoader from 'urdf-loader';


/** Builds a stick model of a parsed URDF robot: tubes for links, cylinders for joints. */
function dress(robot, material, jointMaterial) {
  const up = new THREE.Vector3(0, 1, 0);
  const joints = Object.values(robot.joints);
  for (const j of joints) {
    const parent = j.parent;
    const offset = j.position.clone();
    const len = offset.length();
    if (parent && len > 1e-4) {
      const tube = new THREE.Mesh(new THREE.CylinderGeometry(0.022, 0.022, len, 16), material);
      tube.position.copy(offset.clone().multiplyScalar(0.5));
      tube.quaternion.setFromUnitVectors(up, offset.clone().normalize());
      parent.add(tube);
    }
    if (j.jointType !== 'fixed') {
      const housing = new THREE.Mesh(new THREE.CylinderGeometry(0.04, 0.04, 0.09, 24), jointMaterial);
      housing.quaternion.setFromUnitVectors(up, j.axis.clone().normalize());
      j.add(housing);
    }
  }
  // Child links' origins that sit away from their joint (link offsets inside a link frame).
  const base = new THREE.Mesh(new THREE.CylinderGeometry(0.07, 0.08, 0.04, 24), jointMaterial);
  base.rotation.x = Math.PI / 2;
  base.position.z = -0.02;
  robot.add(base);
}

/** The link at the end of the chain (the flange). */
function endLink(robot) {
  let deepest = robot;
  let depth = -1;
  const walk = (obj, d) => {
    if (obj.isURDFLink && d > depth) { deepest = obj; depth = d; }
    for (const c of obj.children) walk(c, d + 1);
  };
  walk(robot, 0);
  return deepest;
}

export class ArmView {
  /**
   * @param {HTMLElement} host the element the canvas goes in
   * @param {(msg: string) => void} status where to say what the view is doing
   */
  constructor(host, status) {
    this.host = host;
    this.status = status;
    this.robot = null;
    this.ghost = null;
    this.jointNames = [];
    this.dirty = true;
    this.lastFrame = 0;
    /** Most frames a second the view draws (the operator's choice, see setMaxFps). */
    this.frameMs = 1000 / 30;
    /** Frames drawn so far. */
    this.frames = 0;
    this.obstacles = new THREE.Group();
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0xdcdcdc);
    // URDF is z-up; three.js is y-up.
    this.world = new THREE.Group();
    this.world.rotation.x = -Math.PI / 2;
    this.scene.add(this.world);
    this.world.add(this.obstacles);
    const grid = new THREE.GridHelper(2, 20, 0x888888, 0xbbbbbb);
    this.scene.add(grid);
    this.world.add(new THREE.AxesHelper(0.15));
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x666666, 2.2));
    const sun = new THREE.DirectionalLight(0xffffff, 1.5);
    sun.position.set(1, 2, 1.5);
    this.scene.add(sun);
    this.camera = new THREE.PerspectiveCamera(45, 1, 0.01, 20);
    this.renderer = null;
    try {
      this.renderer = new THREE.WebGLRenderer({ antialias: true });
      this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
      host.appendChild(this.renderer.domElement);
      this.controls = new OrbitControls(this.camera, this.renderer.domElement);
      this.controls.addEventListener('change', () => { this.dirty = true; });
    } catch (e) {
      // No WebGL: the model still follows the arm (jointValues), it is just not drawn.
      this.status(`3D view unavailable: this browser has no WebGL (${e.message})`);
    }
    this.resetView();
    new ResizeObserver(() => this.resize()).observe(host);
    this.resize();
    const tick = (t) => {
      requestAnimationFrame(tick);
      if (!this.dirty || t - this.lastFrame < this.frameMs || !this.renderer) return;
      this.lastFrame = t;
      this.dirty = false;
      this.frames++;
      this.renderer.render(this.scene, this.camera);
    };
    requestAnimationFrame(tick);
  }

  /** Caps the frame rate: a software-rendered browser beside the control system wants few. */
  setMaxFps(fps) {
    this.frameMs = 1000 / Math.max(1, fps);
    this.dirty = true;
  }

  resetView() {
    this.camera.position.set(1.05, 0.85, 1.15);
    if (this.controls) {
      this.controls.target.set(0.15, 0.3, 0);
      this.controls.update();
    } else {
      this.camera.lookAt(0.15, 0.3, 0);
    }
    this.dirty = true;
  }

  resize() {
    const w = this.host.clientWidth || 400;
    const h = this.host.clientHeight || 300;
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    if (this.renderer) this.renderer.setSize(w, h, false);
    if (this.renderer) Object.assign(this.renderer.domElement.style, { width: '100%', height: '100%', display: 'block' });
    this.dirty = true;
  }

  /** Loads the arm from URDF text; `names` are the actuated joints in telemetry order. */
  load(urdf, names) {
    const loader = new URDFLoader();
    loader.parseVisual = false;
    loader.parseCollision = false;
    const robot = loader.parse(urdf);
    const ghost = loader.parse(urdf);
    if (this.robot) this.world.remove(this.robot);
    if (this.ghost) this.world.remove(this.ghost);
    dress(robot,
      new THREE.MeshStandardMaterial({ color: 0x9a9a9a, roughness: 0.6 }),
      new THREE.MeshStandardMaterial({ color: 0x505050, roughness: 0.5 }));
    const ghostMat = new THREE.MeshStandardMaterial({ color: 0x3060ff, transparent: true, opacity: 0.25, depthWrite: false });
    dress(ghost, ghostMat, ghostMat);
    for (const j of [...Object.values(robot.joints), ...Object.values(ghost.joints)]) j.ignoreLimits = true;
    const flange = new THREE.AxesHelper(0.1);
    endLink(robot).add(flange);
    const ghostFlange = new THREE.AxesHelper(0.07);
    endLink(ghost).add(ghostFlange);
    ghost.visible = false;
    this.world.add(robot);
    this.world.add(ghost);
    this.robot = robot;
    this.ghost = ghost;
    const movable = Object.values(robot.joints).filter((j) => j.jointType !== 'fixed').map((j) => j.name);
    this.jointNames = names && names.length && names.every((n) => robot.joints[n]) ? names : movable;
    this.dirty = true;
    this.status(`${robot.robotName || 'arm'}: ${this.jointNames.length} joints`);
  }

  /** Shows the arm at `q` (rad, telemetry order). */
  setJoints(q) {
    if (!this.robot) return;
    // Encoder noise moves nothing visible: redraw only for changes over 0.01°.
    this.jointNames.forEach((n, i) => {
      const j = this.robot.joints[n];
      if (i < q.length && Math.abs(j.angle - q[i]) > 2e-4 && j.setJointValue(q[i])) this.dirty = true;
    });
  }

  /** The joint values the model shows now (rad), for tests and readouts. */
  jointValues() {
    if (!this.robot) return [];
    return this.jointNames.map((n) => this.robot.joints[n].angle);
  }

  /** The joint values the ghost shows (rad), or null while it is hidden. */
  ghostValues() {
    if (!this.ghost || !this.ghost.visible) return null;
    return this.jointNames.map((n) => this.ghost.joints[n].angle);
  }

  /** Shows a ghost at `q` (rad), or hides it for null. */
  setGhost(q) {
    if (!this.ghost) return;
    if (!q) {
      if (this.ghost.visible) { this.ghost.visible = false; this.dirty = true; }
      return;
    }
    this.jointNames.forEach((n, i) => { if (i < q.length) this.ghost.joints[n].setJointValue(q[i]); });
    this.ghost.visible = true;
    this.dirty = true;
  }

  /** Draws the simulator's obstacles ({id, obstacle:{kind, …}} as drive-sim reports them). */
  setObstacles(list) {
    const key = JSON.stringify(list || []);
    if (key === this.obstacleKey) return;
    this.obstacleKey = key;
    for (const m of this.obstacles.children) m.geometry.dispose();
    this.obstacles.clear();
    const mat = this.obstacleMaterial ??= new THREE.MeshStandardMaterial({ color: 0x8a7a66, transparent: true, opacity: 0.55 });
    for (const { obstacle: o } of list || []) {
      if (o.kind === 'plane') {
        const m = new THREE.Mesh(new THREE.BoxGeometry(1.6, 1.6, 0.01), mat);
        m.position.fromArray(o.point);
        m.quaternion.setFromUnitVectors(new THREE.Vector3(0, 0, 1), new THREE.Vector3().fromArray(o.normal).normalize());
        this.obstacles.add(m);
      } else if (o.kind === 'box') {
        const [hx, hy, hz] = o.half_extents;
        const m = new THREE.Mesh(new THREE.BoxGeometry(2 * hx, 2 * hy, 2 * hz), mat);
        m.position.fromArray(o.center);
        this.obstacles.add(m);
      }
    }
    this.dirty = true;
  }
}
