// Starts Swagger UI on the server's own contract. No validator badge (it would call
// validator.swagger.io); authorisation is kept in memory only, so a key never lands in storage.
window.ui = SwaggerUIBundle({
  url: "/openapi.json",
  dom_id: "#swagger-ui",
  deepLinking: true,
  presets: [SwaggerUIBundle.presets.apis],
  layout: "BaseLayout",
  validatorUrl: null,
  persistAuthorization: false,
});
