// Starts the Swagger UI of /docs on the server's own OpenAPI description (no inline script: the CSP
// allows scripts from this server only).
"use strict";
window.addEventListener("DOMContentLoaded", function () {
  window.ui = SwaggerUIBundle({ url: "/openapi.json", dom_id: "#swagger-ui", deepLinking: true });
});
