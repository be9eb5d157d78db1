# The C controller against ftact's installed CMake package (firmware_api/install.sh PREFIX):
#
#   cmake -S examples/c -B build -DCMAKE_PREFIX_PATH=PREFIX && cmake --build build
#
# controller links libftact.so.1 (ftact::ftact), controller_static libftact.a (ftact::ftact_static).
cmake_minimum_required(VERSION 3.15...3.31)
project(ftact_controller LANGUAGES C)

set(CMAKE_C_STANDARD 11)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)
set(THREADS_PREFER_PTHREAD_FLAG ON)
find_package(Threads REQUIRED)
find_package(ftact CONFIG REQUIRED)

add_executable(controller controller.c)
target_link_libraries(controller PRIVATE ftact::ftact Threads::Threads)

add_executable(controller_static controller.c)
target_link_libraries(controller_static PRIVATE ftact::ftact_static Threads::Threads)

foreach(exe controller controller_static)
  target_compile_options(${exe} PRIVATE $<$<C_COMPILER_ID:GNU,Clang>:-Wall -Wextra>)
endforeach()
