/* Prints the header's values, sizes and field offsets; tests/layout.rs compares them with the
 * Rust definitions and with DESIGN section 4's values. Compiled as C and as C++ (forward
 * declarations of the named structs must work in both). */
#include <stddef.h>
#include <stdio.h>

#include "ftact.h"

struct ftact_options;      /* forward declarations of the named typedef structs */
struct ftact_step_output;
struct ftact_engine;

#define V(x) printf("%s %lld\n", #x, (long long)(x))
#define S(t) printf("sizeof %s %zu\n", #t, sizeof(t))
#define O(t, f) printf("offsetof %s.%s %zu\n", #t, #f, offsetof(t, f))

int main(void) {
    V(FTACT_ABI_VERSION);
    V(FTACT_OK); V(FTACT_E_INVALID_ARGUMENT); V(FTACT_E_IO); V(FTACT_E_MODEL_FORMAT); V(FTACT_E_UNSUPPORTED);
    V(FTACT_E_BUFFER_TOO_SMALL); V(FTACT_E_NOT_READY); V(FTACT_E_BACKEND); V(FTACT_E_NUMERIC); V(FTACT_E_BUSY);
    V(FTACT_E_INTERNAL);
    V(FTACT_BACKEND_CPU); V(FTACT_BACKEND_WGPU); V(FTACT_FLAG_MLOCK); V(FTACT_FLAG_EXACT_ACTIVATIONS);
    V(FTACT_PIXEL_RGB8); V(FTACT_PIXEL_BGR8); V(FTACT_PIXEL_RGBA8); V(FTACT_PIXEL_BGRA8);
    S(ftact_options); O(ftact_options, struct_size); O(ftact_options, backend); O(ftact_options, flags);
    O(ftact_options, plan_threads); O(ftact_options, act_threads); O(ftact_options, max_frame_width);
    O(ftact_options, max_frame_height); O(ftact_options, max_memory_mib);
    O(ftact_options, reserved);
    S(ftact_image); O(ftact_image, data); O(ftact_image, width); O(ftact_image, height);
    O(ftact_image, stride_bytes); O(ftact_image, format);
    S(ftact_observation); O(ftact_observation, struct_size); O(ftact_observation, images);
    O(ftact_observation, n_images); O(ftact_observation, state); O(ftact_observation, n_state);
    O(ftact_observation, action_mask); O(ftact_observation, n_action_mask); O(ftact_observation, noise);
    O(ftact_observation, n_noise); O(ftact_observation, seed); O(ftact_observation, ctrl_freq);
    S(ftact_step_output); O(ftact_step_output, struct_size); O(ftact_step_output, waypoints);
    O(ftact_step_output, waypoints_capacity); O(ftact_step_output, actions); O(ftact_step_output, actions_capacity);
    O(ftact_step_output, plan_seq); O(ftact_step_output, plan_age_ms); O(ftact_step_output, plan_ms);
    O(ftact_step_output, act_ms);
    S(ftact_model_info); O(ftact_model_info, struct_size); O(ftact_model_info, image_height);
    O(ftact_model_info, image_width); O(ftact_model_info, n_images); O(ftact_model_info, spatial_tokens);
    O(ftact_model_info, latent_steps); O(ftact_model_info, horizon); O(ftact_model_info, action_dim);
    O(ftact_model_info, max_instruction_tokens);
    return 0;
}
