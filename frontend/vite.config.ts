import { defineConfig } from "vite";

// In development the API runs on :8000; the built files are served by the backend itself.
export default defineConfig({
  server: { proxy: { "/api": "http://127.0.0.1:8000" } },
  build: { outDir: "dist", emptyOutDir: true },
});
