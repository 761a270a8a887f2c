//! The list of native script modules. This is the single place where capabilities are
//! registered with the engine: a new capability adds one line here.

use super::ScriptModule;

/// Every native module, in registration order.
pub fn modules() -> Vec<Box<dyn ScriptModule>> {
    vec![
        Box::new(super::core::CoreModule),
        Box::new(super::stage::StageModule),
        Box::new(super::characterize::CharacterizeModule),
        Box::new(super::trial::TrialModule),
        Box::new(super::campaign::CampaignModule),
        Box::new(super::vision::VisionModule),
        Box::new(super::platform::PlatformModule),
    ]
}
