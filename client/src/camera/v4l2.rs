//! `v4l2:/dev/videoN[:WxH@FPS]`: a Video4Linux2 capture device (placeholder until the device path lands).

use super::source::{CameraError, CameraSource, RawFrame};

/// A V4L2 capture device.
#[derive(Debug)]
pub struct V4l2Source {
    spec: String,
}

impl V4l2Source {
    /// Parses `/dev/videoN[:WxH@FPS]` (what follows `v4l2:`) and opens the device.
    ///
    /// # Errors
    /// [`CameraError::Open`] when the device cannot be opened.
    pub fn parse(spec: &str) -> Result<Self, CameraError> {
        Err(CameraError::Open {
            source_name: format!("v4l2:{spec}"),
            reason: "V4L2 capture is not built yet".to_owned(),
        })
    }
}

impl CameraSource for V4l2Source {
    fn describe(&self) -> String {
        format!("v4l2:{}", self.spec)
    }

    fn next_frame(&mut self, _frame: &mut RawFrame) -> Result<(), CameraError> {
        Err(CameraError::Disconnected("not built".to_owned()))
    }
}
