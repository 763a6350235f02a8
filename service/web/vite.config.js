// Build of the nr2 dashboard: `npm run build` writes ../dashboard/ (index.html, assets/), which the
// Python package serves at / (service/api/dashboard.py). Nothing is loaded from elsewhere at run time.
import { defineConfig } from "vite";

export default defineConfig({
  base: "/",
  build: {
    outDir: "../dashboard",
    emptyOutDir: true,
    assetsDir: "assets",
    chunkSizeWarningLimit: 1200,
  },
});
