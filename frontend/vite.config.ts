import { defineConfig } from "vite";

// In development the API runs on :8000; the built files are served by the backend itself.
// The teleop page's chunk carries three.js (about 250 kB gzipped): loaded only when a session opens.
export default defineConfig({
  server: { proxy: { "/api": "http://127.0.0.1:8000" } },
  build: { outDir: "dist", emptyOutDir: true, chunkSizeWarningLimit: 1200 },
});
