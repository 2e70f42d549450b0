export { WebGLRenderer, Scene, PerspectiveCamera, Color, GridHelper, AmbientLight, DirectionalLight, BufferGeometry,
  BufferAttribute, LineSegments, LineBasicMaterial, Mesh, MeshStandardMaterial, MeshBasicMaterial, SphereGeometry, InstancedMesh,
  Object3D, Vector3, Matrix4, Quaternion, CylinderGeometry, DynamicDrawUsage, Sprite, SpriteMaterial, CanvasTexture, Group } from 'three';
export { OrbitControls } from 'three/addons/controls/OrbitControls.js';
