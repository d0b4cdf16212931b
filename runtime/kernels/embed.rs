use super::ShaderSpec;
pub fn variants() -> Vec<ShaderSpec<'static>> {
    vec![]
}
