/* forward.h: running a pass (forward.c), for the infer entry points and the profiler. */
#ifndef PYD_FORWARD_H
#define PYD_FORWARD_H

#include "model.h"
#include "plan.h"

/* Sees each step's output once the step is done, on the thread that called the inference, while
 * no other thread of it runs, with the seconds it took by `clock`. Without a clock the pass runs
 * layer by layer, so that every output is a whole map; with one it runs as it does unobserved,
 * and the members of a band-fused group come after the group, with their time summed over its
 * bands and data NULL (but for the last member's output, which is whole). */
typedef struct pyd_observer {
    void (*on_layer)(void *state, const pyd_step *step, const float *data, double seconds);
    double (*clock)(void);      /* a monotonic clock in seconds, or NULL */
    void *state;
} pyd_observer;

/* Checks everything, grows the workspace if it must (never when it has the capacity, as a
 * caller's buffer does) and runs the pass at `level` on the frame, resized to the network size
 * height x width (0, 0: nominal) unless it has it. `observer` may be NULL. */
pydnet_status pyd_run(const pydnet_model *model, pydnet_workspace *workspace,
                      const pydnet_frame *frame, int32_t height, int32_t width, int32_t level,
                      float *disparity, int32_t out_height, int32_t out_width,
                      const pyd_observer *observer, pydnet_error *error);

/* A float RGB image at the network size as a frame. */
static inline pydnet_frame pyd_image_frame(const float *image, int32_t height, int32_t width) {
    const pydnet_frame f = {image, height, width, 0, PYDNET_FORMAT_RGB_F32};
    return f;
}

#endif /* PYD_FORWARD_H */
